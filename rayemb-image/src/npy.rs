//! NumPy `.npy` arrays as X-ray images: 2-D, C or Fortran order, a few numeric dtypes.

use std::path::Path;

use npyz::{DType, NpyFile, Order, TypeChar};

use crate::error::ImageError;
use crate::image::Image;
use crate::xray_file::{XrayFile, XrayFormat, XrayMeta};

/// Reads a 2-D npy array of `f32`, `f64`, `u8`, `u16`, `i16` or `i32` (either byte order).
pub(crate) fn read_npy(bytes: &[u8], path: &Path) -> Result<XrayFile, ImageError> {
    let decode_error =
        |reason: String| ImageError::Decode { path: path.to_path_buf(), format: XrayFormat::Npy, reason };
    let unsupported_shape = |shape: Vec<u64>| ImageError::UnsupportedShape { path: path.to_path_buf(), shape };
    // npyz allocates the header length the file states before reading it (4 GB from a 15-byte
    // file, found by fuzzing), so the length is checked against the bytes first.
    if let Some((len, start)) = header_length(bytes)
        && start as u64 + len as u64 > bytes.len() as u64
    {
        return Err(decode_error(format!(
            "the header claims {len} bytes from offset {start}, the file has {}",
            bytes.len()
        )));
    }
    // npyz parses the header with a backtracking grammar that takes minutes on a couple of
    // hundred nested braces (found by fuzzing); a real header is one flat dict.
    if let Some(depth) = header_text(bytes).map(nesting_depth)
        && depth > MAX_HEADER_NESTING
    {
        return Err(decode_error(format!(
            "the header nests {depth} brackets deep, more than the {MAX_HEADER_NESTING} of an npy header"
        )));
    }
    // npyz multiplies the dimensions unchecked (a panic in debug builds for a crafted header),
    // so the shape is vetted before npyz sees it.
    if let Some(shape) = header_shape(bytes) {
        if shape.len() != 2 {
            return Err(unsupported_shape(shape));
        }
        crate::limit::check_pixel_count(path, XrayFormat::Npy, shape[0], shape[1])?;
    }
    let npy = NpyFile::new(bytes).map_err(|e| decode_error(e.to_string()))?;
    let shape = npy.shape().to_vec();
    let &[rows, cols] = shape.as_slice() else {
        return Err(unsupported_shape(shape));
    };
    crate::limit::check_pixel_count(path, XrayFormat::Npy, rows, cols)?;
    let dtype = npy.dtype();
    let unsupported_dtype = || ImageError::UnsupportedPixelType {
        path: path.to_path_buf(),
        format: XrayFormat::Npy,
        pixel_type: dtype.descr(),
    };
    let DType::Plain(ts) = &dtype else {
        return Err(unsupported_dtype());
    };
    #[derive(Clone, Copy)]
    enum Kind {
        F32,
        F64,
        U8,
        U16,
        I16,
        I32,
    }
    let kind = match (ts.type_char(), ts.size_field()) {
        (TypeChar::Float, 4) => Kind::F32,
        (TypeChar::Float, 8) => Kind::F64,
        (TypeChar::Uint, 1) => Kind::U8,
        (TypeChar::Uint, 2) => Kind::U16,
        (TypeChar::Int, 2) => Kind::I16,
        (TypeChar::Int, 4) => Kind::I32,
        _ => return Err(unsupported_dtype()),
    };
    // The array must fit in the bytes at hand: this bounds the allocation below by the file
    // size, whatever the header claims.
    let (Ok(height), Ok(width)) = (usize::try_from(rows), usize::try_from(cols)) else {
        return Err(decode_error(format!("shape {shape:?} does not fit in memory")));
    };
    let needed = (height as u128) * (width as u128) * u128::from(ts.size_field());
    if needed > bytes.len() as u128 {
        return Err(decode_error(format!(
            "shape {shape:?} of {ts} needs {needed} data bytes, the file has {} in all",
            bytes.len()
        )));
    }
    let order = npy.order();
    let read = |r: std::io::Result<Vec<f32>>| r.map_err(|e| decode_error(e.to_string()));
    // f64, and i32 beyond 2^24, lose precision as f32, the pixel type of every image here.
    let data = match kind {
        Kind::F32 => read(npy.into_vec::<f32>())?,
        Kind::F64 => read(npy.into_vec::<f64>().map(|v| v.into_iter().map(|x| x as f32).collect()))?,
        Kind::U8 => read(npy.into_vec::<u8>().map(|v| v.into_iter().map(f32::from).collect()))?,
        Kind::U16 => read(npy.into_vec::<u16>().map(|v| v.into_iter().map(f32::from).collect()))?,
        Kind::I16 => read(npy.into_vec::<i16>().map(|v| v.into_iter().map(f32::from).collect()))?,
        Kind::I32 => read(npy.into_vec::<i32>().map(|v| v.into_iter().map(|x| x as f32).collect()))?,
    };
    if data.len() != height * width {
        return Err(decode_error(format!("{} values for shape {shape:?}", data.len())));
    }
    let data = match order {
        Order::C => data,
        // Fortran order stores (r, c) at c * height + r.
        Order::Fortran => (0..height * width).map(|i| data[(i % width) * height + i / width]).collect(),
    };
    let image = Image::new(height, width, data).map_err(|e| decode_error(e.to_string()))?;
    Ok(XrayFile { image, meta: XrayMeta::new(XrayFormat::Npy) })
}

/// The `'shape'` tuple of an npy header, when it can be read as plain integers; `None` leaves
/// the judgement to npyz.
/// The header's length and where it starts: version 1 has a 2-byte length at offset 8,
/// versions 2 and 3 a 4-byte one; `None` for other versions and files too short to say.
fn header_length(bytes: &[u8]) -> Option<(usize, usize)> {
    match *bytes.get(6)? {
        1 => Some((usize::from(u16::from_le_bytes(bytes.get(8..10)?.try_into().ok()?)), 10)),
        2 | 3 => Some((usize::try_from(u32::from_le_bytes(bytes.get(8..12)?.try_into().ok()?)).ok()?, 12)),
        _ => None,
    }
}

/// The deepest nesting of brackets an npy header holds: the dict, a structured dtype's list of
/// tuples, and a sub-array's shape inside them.
const MAX_HEADER_NESTING: usize = 4;

/// The header's bytes, where the file holds them.
fn header_text(bytes: &[u8]) -> Option<&[u8]> {
    let (len, start) = header_length(bytes)?;
    bytes.get(start..start.checked_add(len)?)
}

/// The deepest nesting of `(`, `[` and `{` in `text`, closing brackets unmatched or not.
fn nesting_depth(text: &[u8]) -> usize {
    let (mut depth, mut deepest) = (0usize, 0usize);
    for b in text {
        match b {
            b'(' | b'[' | b'{' => {
                depth += 1;
                deepest = deepest.max(depth);
            }
            b')' | b']' | b'}' => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    deepest
}

fn header_shape(bytes: &[u8]) -> Option<Vec<u64>> {
    let text = std::str::from_utf8(header_text(bytes)?).ok()?;
    // The key, not a record field of the same name: it is the one followed by a colon.
    ["'shape'", "\"shape\""].iter().flat_map(|key| text.match_indices(key)).find_map(|(at, key)| {
        let rest = text[at + key.len()..].trim_start().strip_prefix(':')?.trim_start().strip_prefix('(')?;
        let inner = &rest[..rest.find(')')?];
        inner.split(',').map(str::trim).filter(|s| !s.is_empty()).map(|s| s.parse().ok()).collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy_with_header(header: &str) -> Vec<u8> {
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        out
    }

    #[test]
    fn header_shape_reads_the_shape_key_only() {
        let h = npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }\n");
        assert_eq!(header_shape(&h), Some(vec![3, 4]));
        let one = npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (5,), }\n");
        assert_eq!(header_shape(&one), Some(vec![5]));
        let record = npy_with_header("{'descr': [('shape', '<f4')], 'fortran_order': False, 'shape': (2, 2), }");
        assert_eq!(header_shape(&record), Some(vec![2, 2]));
        assert_eq!(header_shape(b"\x93NUMPY\x01"), None);
    }

    #[test]
    fn a_header_length_the_file_does_not_hold_is_refused_before_it_is_allocated() {
        // The fuzzer's 15 bytes: version 3, a header length of 0xFFF10876.
        let bytes = b"\x93NUMPY\x03\x00\x76\x08\xf1\xff\xff\xff\x5e";
        let err = read_npy(bytes, Path::new("x.npy")).unwrap_err();
        assert!(err.to_string().contains("claims 4293986422 bytes from offset 12, the file has 15"), "{err}");
        // Version 1: 2-byte length.
        let mut short = npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (1, 1), }\n");
        short.truncate(20);
        let err = read_npy(&short, Path::new("x.npy")).unwrap_err();
        assert!(err.to_string().contains("the file has 20"), "{err}");
    }

    #[test]
    fn a_deeply_nested_header_is_refused_before_it_is_parsed() {
        // The fuzzer's hang: a dict opened 150 times (npyz's grammar backtracks for minutes).
        let header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': (64, 64),{}", "{".repeat(150));
        let t = std::time::Instant::now();
        let err = read_npy(&npy_with_header(&header), Path::new("x.npy")).unwrap_err();
        assert!(err.to_string().contains("nests 151 brackets deep"), "{err}");
        assert!(t.elapsed().as_secs_f64() < 1.0);
        // A structured dtype with a sub-array nests four deep: read as far as its dtype.
        let record = npy_with_header("{'descr': [('a', '<f4', (2,))], 'fortran_order': False, 'shape': (1, 1), }");
        let err = read_npy(&record, Path::new("x.npy")).unwrap_err();
        assert!(!err.to_string().contains("nests"), "{err}");
    }

    #[test]
    fn a_huge_shape_is_an_error_not_a_panic() {
        let huge = npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (4294967296, 4294967296), }\n");
        let err = read_npy(&huge, Path::new("h.npy")).unwrap_err();
        assert!(matches!(err, ImageError::TooLarge { height: 4294967296, .. }), "{err}");
        let cube =
            npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (0, 4294967296, 4294967296), }\n");
        let err = read_npy(&cube, Path::new("c.npy")).unwrap_err();
        assert!(matches!(err, ImageError::UnsupportedShape { ref shape, .. } if shape.len() == 3), "{err}");
        // A 2-D header within the limit claiming more data than the file holds.
        let big = npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (4000, 4000), }\n");
        let err = read_npy(&big, Path::new("b.npy")).unwrap_err();
        assert!(err.to_string().contains("needs 64000000 data bytes"), "{err}");
    }
}
