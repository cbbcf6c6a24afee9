//! A PNG encoder for 8-bit RGB images: a few chunks around a zlib stream (PNG specification,
//! ISO/IEC 15948). Written here rather than taken from the `png` crate because plots need
//! nothing more and the crate with its two extra deflate implementations costs build time.

use std::io::Write;

use flate2::Crc;
use flate2::write::ZlibEncoder;

const SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];

/// Encodes `rgb` (rows top to bottom, 3 bytes a pixel) as a PNG file.
pub fn encode_rgb(width: u32, height: u32, rgb: &[u8]) -> Vec<u8> {
    let row = width as usize * 3;
    assert_eq!(rgb.len(), row * height as usize, "buffer size");
    let mut out = SIGNATURE.to_vec();
    let mut header = Vec::with_capacity(13);
    header.extend_from_slice(&width.to_be_bytes());
    header.extend_from_slice(&height.to_be_bytes());
    // Bit depth 8, colour type 2 (RGB), deflate, adaptive filtering, no interlace.
    header.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(&mut out, *b"IHDR", &header);
    // Filter type 1 (Sub) on every row: plots are mostly runs of one colour, which Sub turns
    // into runs of zeros that deflate well.
    let mut filtered = Vec::with_capacity((row + 1) * height as usize);
    for line in rgb.chunks_exact(row.max(1)).take(height as usize) {
        filtered.push(1);
        for (i, &b) in line.iter().enumerate() {
            let left = if i >= 3 { line[i - 3] } else { 0 };
            filtered.push(b.wrapping_sub(left));
        }
    }
    // Level 3: on a recipe's plots within 10 % of level 6's size in two thirds of its time
    // (the adev plot: 72 KB in 36 ms at level 6, 78 KB in 25 ms at level 3, 140 KB in 15 ms at
    // level 1).
    let mut z = ZlibEncoder::new(Vec::new(), flate2::Compression::new(3));
    z.write_all(&filtered).expect("writing to memory");
    chunk(&mut out, *b"IDAT", &z.finish().expect("writing to memory"));
    chunk(&mut out, *b"IEND", &[]);
    out
}

fn chunk(out: &mut Vec<u8>, kind: [u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    out.extend_from_slice(&kind);
    out.extend_from_slice(data);
    let mut crc = Crc::new();
    crc.update(&kind);
    crc.update(data);
    out.extend_from_slice(&crc.sum().to_be_bytes());
}

#[cfg(test)]
mod tests {
    use std::io::Read;

    use super::*;

    /// Decodes what [`encode_rgb`] writes, independently: checks every chunk's CRC, inflates the
    /// data and undoes the filters by the specification's definitions of each filter type.
    fn decode(png: &[u8]) -> (u32, u32, Vec<u8>) {
        assert_eq!(png[..8], SIGNATURE);
        let mut pos = 8;
        let (mut w, mut h, mut idat) = (0, 0, Vec::new());
        let mut kinds = Vec::new();
        while pos < png.len() {
            let len = u32::from_be_bytes(png[pos..pos + 4].try_into().unwrap()) as usize;
            let kind = &png[pos + 4..pos + 8];
            let data = &png[pos + 8..pos + 8 + len];
            let stored = u32::from_be_bytes(png[pos + 8 + len..pos + 12 + len].try_into().unwrap());
            let mut crc = Crc::new();
            crc.update(&png[pos + 4..pos + 8 + len]);
            assert_eq!(
                crc.sum(),
                stored,
                "CRC of {}",
                String::from_utf8_lossy(kind)
            );
            match kind {
                b"IHDR" => {
                    w = u32::from_be_bytes(data[0..4].try_into().unwrap());
                    h = u32::from_be_bytes(data[4..8].try_into().unwrap());
                    assert_eq!(data[8..], [8, 2, 0, 0, 0]);
                }
                b"IDAT" => idat.extend_from_slice(data),
                _ => {}
            }
            kinds.push(String::from_utf8_lossy(kind).to_string());
            pos += 12 + len;
        }
        assert_eq!(kinds.first().map(String::as_str), Some("IHDR"));
        assert_eq!(kinds.last().map(String::as_str), Some("IEND"));
        let mut raw = Vec::new();
        flate2::read::ZlibDecoder::new(&idat[..])
            .read_to_end(&mut raw)
            .unwrap();
        let row = w as usize * 3;
        let mut pixels: Vec<u8> = Vec::new();
        for y in 0..h as usize {
            let line = &raw[y * (row + 1)..(y + 1) * (row + 1)];
            for i in 0..row {
                let a = if i >= 3 { pixels[y * row + i - 3] } else { 0 };
                let b = if y > 0 { pixels[(y - 1) * row + i] } else { 0 };
                let v = match line[0] {
                    0 => line[1 + i],
                    1 => line[1 + i].wrapping_add(a),
                    2 => line[1 + i].wrapping_add(b),
                    f => panic!("filter {f} not expected"),
                };
                pixels.push(v);
            }
        }
        (w, h, pixels)
    }

    #[test]
    fn images_round_trip_through_an_independent_decoder() {
        let (w, h) = (37, 11);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7919) % 251) as u8).collect();
        let png = encode_rgb(w, h, &rgb);
        assert_eq!(decode(&png), (w, h, rgb));
    }

    #[test]
    fn flat_images_compress_well() {
        let rgb = vec![255u8; 600 * 400 * 3];
        let png = encode_rgb(600, 400, &rgb);
        assert!(png.len() < 4_000, "{} bytes", png.len());
        assert_eq!(decode(&png).2, rgb);
    }
}
