// The viewer side of diaphane/view/protocol.py: frame headers and control messages.
// A browser is sent only these codecs (ids 0..2); the others of the table are
// turned into one of them before they reach it.
export const HEADER_BYTES = 64;
const CODECS = ["jpeg", "png", "raw"];

export function parseFrame(buffer) {
  const v = new DataView(buffer);
  const magic = String.fromCharCode(v.getUint8(0), v.getUint8(1), v.getUint8(2), v.getUint8(3));
  if (magic !== "DPHF") throw new Error("not a diaphane frame");
  let o = 4;
  const u16 = () => { const x = v.getUint16(o, true); o += 2; return x; };
  const u32 = () => { const x = v.getUint32(o, true); o += 4; return x; };
  const f32 = () => { const x = v.getFloat32(o, true); o += 4; return x; };
  const version = u16(), codec = CODECS[u16()], frame = u32(), seq = u32();
  const fullW = u16(), fullH = u16(), x = u16(), y = u16(), w = u16(), h = u16();
  const pieces = u16(), piece = u16();
  const level = v.getUint8(o), dataLevel = v.getUint8(o + 1); o += 2;
  const renderMs = f32(), compositeMs = f32(), encodeMs = f32(), timeStep = u32(), nbytes = u32();
  return { version, codec, frame, seq, fullW, fullH, x, y, w, h, pieces, piece, level, dataLevel, renderMs, compositeMs,
           encodeMs, timeStep, nbytes, payload: new Uint8Array(buffer, HEADER_BYTES, nbytes) };
}

export async function decodePiece(f) {
  if (f.codec === "raw") {
    const rgba = new Uint8ClampedArray(f.w * f.h * 4);
    for (let i = 0, j = 0; i < f.w * f.h; i++, j += 3) {
      rgba[4 * i] = f.payload[j]; rgba[4 * i + 1] = f.payload[j + 1]; rgba[4 * i + 2] = f.payload[j + 2]; rgba[4 * i + 3] = 255;
    }
    return new ImageData(rgba, f.w, f.h);
  }
  const blob = new Blob([f.payload], { type: f.codec === "jpeg" ? "image/jpeg" : "image/png" });
  return await createImageBitmap(blob);
}
