//! The length guard: element headers walked over the raw bytes before dicom-object parses them,
//! because it allocates what a length field claims before it reads the value.

/// Walks the element headers of a Part 10 file (from its 128-byte preamble on) the way
/// dicom-object reads them, and fails when one claims more value bytes than the file has left.
///
/// dicom-object allocates and zero-fills a value's declared length before reading it, so a
/// flipped bit in a length field of a 1 kB file costs gigabytes and seconds; this walk turns
/// that into an immediate error. It is conservative: what it does not follow (a `UN` of
/// undefined length, a deflated data set, a meta group without its group length) ends the
/// walk without an error and leaves the judgement to the parser.
///
/// [`DicomFile::open`](super::DicomFile::open) and [`DicomFile::from_bytes`](super::DicomFile::from_bytes)
/// run it; it is public for readers that hold bytes of their own.
///
/// ```
/// // A data set whose one element claims 4 GB of value bytes.
/// let mut file = vec![0u8; 128];
/// file.extend_from_slice(b"DICM");
/// file.extend_from_slice(&[0x02, 0x00, 0x00, 0x00, b'U', b'L', 4, 0, 0, 0, 0, 0]);
/// assert!(rayemb_image::check_dicom_lengths(&file).is_ok());
/// let mut meta = vec![0x02, 0x00, 0x10, 0x00, b'U', b'I', 20, 0];
/// meta.extend_from_slice(b"1.2.840.10008.1.2.1\0");
/// file[140..144].copy_from_slice(&(meta.len() as u32).to_le_bytes()); // the meta group's length
/// file.extend_from_slice(&meta);
/// file.extend_from_slice(&[0xE0, 0x7F, 0x10, 0x00, b'O', b'W', 0, 0, 0xF0, 0xFF, 0xFF, 0xFF]);
/// let err = rayemb_image::check_dicom_lengths(&file).unwrap_err();
/// assert!(err.contains("(7FE0,0010)") && err.contains("4294967280"), "{err}");
/// ```
pub fn check_dicom_lengths(bytes: &[u8]) -> Result<(), String> {
    // The file meta group: explicit VR little endian, as long as its group length says.
    let meta = Walk { bytes, explicit: true, big: false };
    let mut pos = 132;
    let Some(Header { group: 0x0002, element: 0x0000, size: 8, len: 4, .. }) = meta.header(pos) else {
        return Ok(());
    };
    let Some(group_length) = meta.u32_at(pos + 8) else { return Ok(()) };
    pos += 12;
    let (mut read, mut ts) = (0u64, None);
    while read < u64::from(group_length) {
        let Some(h) = meta.header(pos) else { return Ok(()) };
        if h.len == UNDEFINED_LENGTH {
            return Ok(());
        }
        h.check_fits(bytes, pos)?;
        if (h.group, h.element) == (0x0002, 0x0010) {
            let value = &bytes[pos + h.size..pos + h.size + h.len as usize];
            ts = Some(String::from_utf8_lossy(value).trim_matches(['\0', ' ']).to_string());
        }
        pos += h.size + h.len as usize;
        read += h.size as u64 + u64::from(h.len);
    }
    let data = match ts.as_deref() {
        Some("1.2.840.10008.1.2") => Walk { bytes, explicit: false, big: false },
        Some("1.2.840.10008.1.2.2") => Walk { bytes, explicit: true, big: true },
        // Deflated: the rest is a zlib stream, not headers.
        Some("1.2.840.10008.1.2.1.99") | None => return Ok(()),
        Some(_) => Walk { bytes, explicit: true, big: false },
    };

    // The data set. Sequences and items are walked into (their contents are elements again),
    // fragments of encapsulated pixel data are skipped.
    let mut in_pixel_data = false;
    while let Some(h) = data.header(pos) {
        if h.len != UNDEFINED_LENGTH {
            h.check_fits(bytes, pos)?;
        }
        let value_start = pos + h.size;
        let into = match (h.group, h.element) {
            (0xFFFE, 0xE000) => !in_pixel_data,
            (0xFFFE, 0xE0DD) => {
                in_pixel_data = false;
                false
            }
            (0xFFFE, _) => false,
            _ if h.len == UNDEFINED_LENGTH => {
                if h.vr == Some(*b"UN") {
                    // Its items are implicit VR whatever the data set says: beyond this walk.
                    return Ok(());
                }
                in_pixel_data = (h.group, h.element) == (0x7FE0, 0x0010);
                true
            }
            _ => match h.vr {
                Some(vr) => vr == *b"SQ",
                // Implicit VR does not say which elements are sequences: one whose value
                // starts with an item that fits is read as one, as the parser does from its
                // dictionary. Pixel data never is.
                None => {
                    (h.group, h.element) != (0x7FE0, 0x0010)
                        && h.len >= 8
                        && data.u16_at(value_start) == Some(0xFFFE)
                        && data.u16_at(value_start + 2) == Some(0xE000)
                        && data.u32_at(value_start + 4).is_some_and(|l| l == UNDEFINED_LENGTH || l <= h.len - 8)
                }
            },
        };
        pos = if into || h.len == UNDEFINED_LENGTH { value_start } else { value_start + h.len as usize };
    }
    Ok(())
}

/// The length field of sequences, items and encapsulated pixel data that end at a delimiter.
const UNDEFINED_LENGTH: u32 = u32::MAX;

/// Reads element headers from raw bytes in one encoding.
struct Walk<'a> {
    bytes: &'a [u8],
    explicit: bool,
    big: bool,
}

/// One element header as dicom-encoding reads it.
struct Header {
    group: u16,
    element: u16,
    /// The VR of explicit VR elements other than items and delimiters.
    vr: Option<[u8; 2]>,
    /// Header bytes: 8, or 12 for the 4-byte-length VRs.
    size: usize,
    len: u32,
}

impl Header {
    /// An error when the value, at `pos + size`, runs past the end of `bytes`.
    fn check_fits(&self, bytes: &[u8], pos: usize) -> Result<(), String> {
        let left = bytes.len().saturating_sub(pos + self.size);
        if self.len as usize > left {
            return Err(format!(
                "element ({:04X},{:04X}) at byte {pos} declares {} value bytes, only {left} remain",
                self.group, self.element, self.len
            ));
        }
        Ok(())
    }
}

impl Walk<'_> {
    fn u16_at(&self, at: usize) -> Option<u16> {
        let b: [u8; 2] = self.bytes.get(at..at.checked_add(2)?)?.try_into().ok()?;
        Some(if self.big { u16::from_be_bytes(b) } else { u16::from_le_bytes(b) })
    }

    fn u32_at(&self, at: usize) -> Option<u32> {
        let b: [u8; 4] = self.bytes.get(at..at.checked_add(4)?)?.try_into().ok()?;
        Some(if self.big { u32::from_be_bytes(b) } else { u32::from_le_bytes(b) })
    }

    /// The header at `pos`, `None` where the bytes end first.
    fn header(&self, pos: usize) -> Option<Header> {
        const SHORT_VRS: [&[u8; 2]; 21] = [
            b"AE", b"AS", b"AT", b"CS", b"DA", b"DS", b"DT", b"FL", b"FD", b"IS", b"LO", b"LT", b"PN", b"SH", b"SL",
            b"SS", b"ST", b"TM", b"UI", b"UL", b"US",
        ];
        let (group, element) = (self.u16_at(pos)?, self.u16_at(pos.checked_add(2)?)?);
        if group == 0xFFFE || !self.explicit {
            // Items and delimiters carry no VR, in either encoding.
            return Some(Header { group, element, vr: None, size: 8, len: self.u32_at(pos + 4)? });
        }
        let vr: [u8; 2] = self.bytes.get(pos + 4..pos + 6)?.try_into().ok()?;
        // As in dicom-encoding: every other VR, unknown ones included (read as UN), has two
        // reserved bytes and a 4-byte length.
        Some(if SHORT_VRS.iter().any(|v| **v == vr) {
            Header { group, element, vr: Some(vr), size: 8, len: u32::from(self.u16_at(pos + 6)?) }
        } else {
            Header { group, element, vr: Some(vr), size: 12, len: self.u32_at(pos + 8)? }
        })
    }
}
