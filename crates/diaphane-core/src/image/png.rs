//! PNG encoding of 8-bit frames.

use crate::error::{Error, Result};

/// Encode 8-bit RGB (3 channels) or RGBA (4 channels) rows as PNG.
pub fn encode_png(pixels: &[u8], width: u32, height: u32, channels: u8, fast: bool) -> Result<Vec<u8>> {
    let color = match channels {
        1 => png::ColorType::Grayscale,
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        c => return Err(Error::Encode(format!("PNG needs 1, 3 or 4 channels, got {c}"))),
    };
    if pixels.len() != width as usize * height as usize * channels as usize {
        return Err(Error::Encode(format!(
            "{} bytes do not make a {width}x{height} image of {channels} channels",
            pixels.len()
        )));
    }
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, width, height);
        enc.set_color(color);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(if fast { png::Compression::Fast } else { png::Compression::Balanced });
        let mut w = enc.write_header().map_err(|e| Error::Encode(e.to_string()))?;
        w.write_image_data(pixels).map_err(|e| Error::Encode(e.to_string()))?;
    }
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_header() {
        let px = vec![255u8; 4 * 3 * 3];
        let data = encode_png(&px, 4, 3, 3, true).unwrap();
        assert_eq!(&data[1..4], b"PNG");
        assert!(encode_png(&px, 5, 3, 3, true).is_err());
    }
}
