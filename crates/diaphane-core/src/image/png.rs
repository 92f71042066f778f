//! PNG encoding and decoding of 8-bit frames.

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

/// Decode an 8-bit PNG (grey, grey + alpha, RGB or RGBA; CRCs and the Adler-32
/// checksum verified): `(rows, width, height, channels)`.
pub fn decode_png(data: &[u8]) -> Result<(Vec<u8>, u32, u32, u8)> {
    let bad = |e: png::DecodingError| Error::Encode(format!("PNG: {e}"));
    let mut dec = png::Decoder::new(std::io::Cursor::new(data));
    dec.ignore_checksums(false);
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec.read_info().map_err(bad)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| Error::Encode("PNG: image too large to decode".into()))?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(bad)?;
    if info.bit_depth != png::BitDepth::Eight {
        return Err(Error::Encode(format!("PNG: {:?} bits per channel; only 8 are decoded", info.bit_depth)));
    }
    let channels = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => return Err(Error::Encode("PNG: palette left unexpanded".into())),
    };
    buf.truncate(info.buffer_size());
    Ok((buf, info.width, info.height, channels))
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

    #[test]
    fn png_decodes_what_it_encodes_and_refuses_a_corrupt_stream() {
        let px: Vec<u8> = (0..5 * 3 * 3).map(|i| (i * 37 % 256) as u8).collect();
        let data = encode_png(&px, 5, 3, 3, true).unwrap();
        let (back, w, h, c) = decode_png(&data).unwrap();
        assert_eq!((w, h, c), (5, 3, 3));
        assert_eq!(back, px);
        let mut bad = data.clone();
        let n = bad.len();
        bad[n - 20] ^= 0x55; // inside the IDAT chunk: its CRC no longer matches
        assert!(decode_png(&bad).is_err());
    }
}
