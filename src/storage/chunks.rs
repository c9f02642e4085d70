//! Append-only, checksummed chunks of a run's raw data, written while the run is acquired.
//!
//! A histogram counts as stored only once the chunk holding it is on disk (`fsync`), so the
//! progress a client sees never runs ahead of what survives a crash. After a `kill -9` or a
//! power cut, everything up to the last complete chunk is readable; a torn final chunk fails
//! its checksum (or is visibly short) and is ignored.
//!
//! # File format (`histograms.chunks`, version 1)
//!
//! All integers are little-endian. The file starts with a 32-byte header:
//!
//! | bytes  | field                                   |
//! |--------|-----------------------------------------|
//! | 0..8   | magic `R3DCHIST`                        |
//! | 8..12  | format version, u32 (= 1)               |
//! | 12..20 | cells, u64 (pixels per pattern, ≥ 1)    |
//! | 20..28 | bins, u64 (histogram bins, ≥ 1)         |
//! | 28..32 | CRC-32 of bytes 0..28, u32              |
//!
//! Chunks follow back to back, each a 28-byte chunk header and its payload:
//!
//! | bytes  | field                                                    |
//! |--------|----------------------------------------------------------|
//! | 0..4   | magic `CHNK`                                             |
//! | 4..12  | index of the chunk's first pattern in the run, u64       |
//! | 12..16 | pattern count, u32                                       |
//! | 16..24 | payload length in bytes, u64                             |
//! | 24..28 | CRC-32 of chunk-header bytes 0..24 followed by the payload |
//!
//! The payload holds `count` records of `8·⌈cells/64⌉ + 1 + 4·bins` bytes: the pattern's
//! bit-packed u64 words (cell `i` is bit `i % 64` of word `i / 64`), a saturated flag byte
//! (0 or 1), then the `bins` u32 counts. A chunk is valid only if it is complete, its checksum
//! matches, its payload length equals `count` records, and its first pattern index equals the
//! number of patterns before it; reading stops at the first chunk that is not.

use super::{Result, StorageError};
use std::fs::{File, OpenOptions};
use std::io::{ErrorKind, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The name of the chunk file inside a run folder.
pub const CHUNK_FILE: &str = "histograms.chunks";

const FILE_MAGIC: [u8; 8] = *b"R3DCHIST";
const FORMAT_VERSION: u32 = 1;
const FILE_HEADER_LEN: usize = 32;
const CHUNK_MAGIC: [u8; 4] = *b"CHNK";
const CHUNK_HEADER_LEN: usize = 28;

/// Bytes of one stored pattern, or `None` when `cells`/`bins` are too large to address.
fn record_len(cells: usize, bins: usize) -> Option<usize> {
    cells
        .div_ceil(64)
        .checked_mul(8)?
        .checked_add(1)?
        .checked_add(bins.checked_mul(4)?)
}

fn file_header(cells: u64, bins: u64) -> [u8; FILE_HEADER_LEN] {
    let mut h = [0u8; FILE_HEADER_LEN];
    h[0..8].copy_from_slice(&FILE_MAGIC);
    h[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    h[12..20].copy_from_slice(&cells.to_le_bytes());
    h[20..28].copy_from_slice(&bins.to_le_bytes());
    let crc = crc32fast::hash(&h[0..28]);
    h[28..32].copy_from_slice(&crc.to_le_bytes());
    h
}

fn chunk_crc(header_fields: &[u8], payload: &[u8]) -> u32 {
    let mut hasher = crc32fast::Hasher::new();
    hasher.update(header_fields);
    hasher.update(payload);
    hasher.finalize()
}

fn le_u32(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    if let Some(s) = b.get(at..at + 4) {
        a.copy_from_slice(s);
    }
    u32::from_le_bytes(a)
}

fn le_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    if let Some(s) = b.get(at..at + 8) {
        a.copy_from_slice(s);
    }
    u64::from_le_bytes(a)
}

/// Writes one run's chunk file; patterns are buffered by [`append`](Self::append) and become
/// durable together on [`flush`](Self::flush), so the caller chooses the trade-off between
/// fsync rate and what a crash may lose.
#[derive(Debug)]
pub struct ChunkWriter {
    file: File,
    path: PathBuf,
    cells: usize,
    bins: usize,
    words: usize,
    /// Records of the pending patterns, already encoded.
    payload: Vec<u8>,
    pending: usize,
    durable: u64,
    /// File length up to the end of the last durable chunk; the next chunk is written here.
    end: u64,
    /// Set when a failed write could not be undone; the file's tail is then unknown.
    broken: Option<String>,
}

impl ChunkWriter {
    /// Creates the file (fails if it exists), writes and fsyncs the header (and fsyncs the directory).
    pub fn create(dir: &Path, cells: usize, bins: usize) -> Result<Self> {
        if cells == 0 || bins == 0 {
            return Err(StorageError::invalid(format!(
                "a chunk file needs at least one cell and one bin, got cells={cells}, bins={bins}"
            )));
        }
        let (cells_u64, bins_u64) = match (u64::try_from(cells), u64::try_from(bins)) {
            (Ok(c), Ok(b)) if record_len(cells, bins).is_some() => (c, b),
            _ => {
                return Err(StorageError::invalid(format!(
                    "cells={cells}, bins={bins} make a pattern record too large to address"
                )))
            }
        };
        let path = dir.join(CHUNK_FILE);
        let mut file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| StorageError::io(&path, e))?;
        let header = file_header(cells_u64, bins_u64);
        super::faults::check_write(&path, header.len() as u64)
            .and_then(|()| file.write_all(&header))
            .map_err(|e| StorageError::from_io(&path, e))?;
        // sync_all, not sync_data: the file's size and existence are metadata too.
        file.sync_all()
            .map_err(|e| StorageError::from_io(&path, e))?;
        sync_dir(dir)?;
        Ok(ChunkWriter {
            file,
            path,
            cells,
            bins,
            words: cells.div_ceil(64),
            payload: Vec::new(),
            pending: 0,
            durable: 0,
            end: FILE_HEADER_LEN as u64,
            broken: None,
        })
    }

    /// The chunk file, for messages.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn check_usable(&self) -> Result<()> {
        match &self.broken {
            Some(why) => Err(StorageError::io(
                &self.path,
                format!("writer unusable after an earlier failure: {why}"),
            )),
            None => Ok(()),
        }
    }

    /// Buffers one pattern; the lengths are checked here so a bad caller cannot write a chunk
    /// that the reader would have to reject.
    pub fn append(&mut self, pattern_words: &[u64], counts: &[u32], saturated: bool) -> Result<()> {
        self.check_usable()?;
        let index = self.durable + self.pending as u64;
        if pattern_words.len() != self.words {
            return Err(StorageError::invalid(format!(
                "pattern {index}: expected {} pattern words for {} cells, got {}",
                self.words,
                self.cells,
                pattern_words.len()
            )));
        }
        if counts.len() != self.bins {
            return Err(StorageError::invalid(format!(
                "pattern {index}: expected {} histogram bins, got {}",
                self.bins,
                counts.len()
            )));
        }
        if u32::try_from(self.pending).map_or(true, |p| p == u32::MAX) {
            return Err(StorageError::invalid(format!(
                "pattern {index}: {} patterns pending, the most one chunk can hold; flush first",
                self.pending
            )));
        }
        for w in pattern_words {
            self.payload.extend_from_slice(&w.to_le_bytes());
        }
        self.payload.push(u8::from(saturated));
        for c in counts {
            self.payload.extend_from_slice(&c.to_le_bytes());
        }
        self.pending += 1;
        Ok(())
    }

    /// Patterns appended but not yet durable.
    pub fn pending(&self) -> usize {
        self.pending
    }

    /// Writes the pending patterns as one chunk and fsyncs (File::sync_data); returns the number of patterns now durable. No-op when nothing is pending.
    ///
    /// On failure the pending patterns stay buffered and the file is cut back to its last
    /// durable chunk, so a later flush can retry without leaving a torn chunk in the middle.
    pub fn flush(&mut self) -> Result<u64> {
        self.check_usable()?;
        if self.pending == 0 {
            return Ok(self.durable);
        }
        let count = u32::try_from(self.pending).map_err(|_| {
            StorageError::invalid(format!("{} patterns pending in one chunk", self.pending))
        })?;
        let mut chunk = Vec::with_capacity(CHUNK_HEADER_LEN + self.payload.len());
        chunk.extend_from_slice(&CHUNK_MAGIC);
        chunk.extend_from_slice(&self.durable.to_le_bytes());
        chunk.extend_from_slice(&count.to_le_bytes());
        chunk.extend_from_slice(&(self.payload.len() as u64).to_le_bytes());
        let crc = chunk_crc(&chunk, &self.payload);
        chunk.extend_from_slice(&crc.to_le_bytes());
        chunk.extend_from_slice(&self.payload);

        let written = super::faults::check_write(&self.path, chunk.len() as u64)
            .and_then(|()| self.file.seek(SeekFrom::Start(self.end)))
            .and_then(|_| self.file.write_all(&chunk))
            .and_then(|()| self.file.sync_data());
        if let Err(e) = written {
            // Undo whatever part reached the file; if that fails too, the tail is unknown and
            // appending after it could hide later chunks behind a torn one.
            if let Err(cut) = self.file.set_len(self.end) {
                self.broken = Some(format!("{e}; truncating back also failed: {cut}"));
            }
            return Err(StorageError::from_io(&self.path, e));
        }
        self.end += chunk.len() as u64;
        self.durable += u64::from(count);
        self.pending = 0;
        self.payload.clear();
        Ok(self.durable)
    }

    /// Patterns known to be on disk; the figure progress reports may show.
    pub fn durable(&self) -> u64 {
        self.durable
    }
}

/// Makes a new directory entry durable: without it the file may vanish after a power cut even
/// though its data was synced.
pub(crate) fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(|e| StorageError::io(dir, e))?;
    }
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// Everything durable in a chunk file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChunkRead {
    /// Pixels per pattern, from the file header.
    pub cells: usize,
    /// Histogram bins per pattern, from the file header.
    pub bins: usize,
    /// bit-packed words of every durable pattern, concatenated (cells.div_ceil(64) per pattern)
    pub pattern_words: Vec<u64>,
    /// Histogram counts of every durable pattern, concatenated (`bins` per pattern).
    pub counts: Vec<u32>,
    /// Whether each pattern's detector saturated.
    pub saturated: Vec<bool>,
    /// Patterns read.
    pub patterns: usize,
    /// Chunks read.
    pub chunks: usize,
    /// Bytes after the last good chunk (a torn write), 0 when the file ends cleanly.
    pub trailing_bytes: u64,
    /// Why reading stopped before the end of the file, if it did ("chunk 7 at byte 123: checksum mismatch").
    pub damage: Option<String>,
}

/// Reads the file header and checks it; any fault here is fatal, since without cells and bins
/// nothing after it can be decoded.
fn read_file_header(file: &mut File, path: &Path, len: u64) -> Result<(usize, usize)> {
    if len < FILE_HEADER_LEN as u64 {
        return Err(StorageError::corrupt(
            path,
            format!("file is {len} bytes, shorter than its {FILE_HEADER_LEN}-byte header"),
        ));
    }
    let mut h = [0u8; FILE_HEADER_LEN];
    file.read_exact(&mut h)
        .map_err(|e| StorageError::io(path, e))?;
    if h[0..8] != FILE_MAGIC {
        return Err(StorageError::corrupt(
            path,
            "not a chunk file (bad magic in header)",
        ));
    }
    let stored_crc = le_u32(&h, 28);
    if crc32fast::hash(&h[0..28]) != stored_crc {
        return Err(StorageError::corrupt(path, "file header checksum mismatch"));
    }
    let version = le_u32(&h, 8);
    if version != FORMAT_VERSION {
        return Err(StorageError::corrupt(
            path,
            format!(
                "format version {version} is not supported (this program reads {FORMAT_VERSION})"
            ),
        ));
    }
    let (cells, bins) = (le_u64(&h, 12), le_u64(&h, 20));
    match (usize::try_from(cells), usize::try_from(bins)) {
        (Ok(c), Ok(b)) if c > 0 && b > 0 && record_len(c, b).is_some() => Ok((c, b)),
        _ => Err(StorageError::corrupt(
            path,
            format!("header declares cells={cells}, bins={bins}; both must be ≥ 1 and addressable"),
        )),
    }
}

/// Reads every complete, checksum-valid chunk in order; stops at the first bad or torn one (reported in `damage`). A bad file header is an error (Corrupt). Chunks must be contiguous (first pattern index == patterns so far) else stop with damage. Never panics, never allocates more than the file size justifies (validate lengths against the remaining file size before allocating).
pub fn read_chunks(dir: &Path) -> Result<ChunkRead> {
    let path = dir.join(CHUNK_FILE);
    let mut file = File::open(&path).map_err(|e| StorageError::io(&path, e))?;
    let len = file
        .metadata()
        .map_err(|e| StorageError::io(&path, e))?
        .len();
    let (cells, bins) = read_file_header(&mut file, &path, len)?;
    let words = cells.div_ceil(64);
    // Checked by read_file_header; the fallback is never taken.
    let record = record_len(cells, bins).unwrap_or(usize::MAX);

    let mut out = ChunkRead {
        cells,
        bins,
        pattern_words: Vec::new(),
        counts: Vec::new(),
        saturated: Vec::new(),
        patterns: 0,
        chunks: 0,
        trailing_bytes: 0,
        damage: None,
    };
    let mut pos = FILE_HEADER_LEN as u64;
    let mut payload = Vec::new();
    loop {
        let remaining = len.saturating_sub(pos);
        if remaining == 0 {
            break;
        }
        let at = format!("chunk {} at byte {pos}", out.chunks);
        match read_chunk(&mut file, &path, remaining, &mut payload)? {
            Err(why) => {
                out.damage = Some(format!("{at}: {why}"));
                out.trailing_bytes = remaining;
                break;
            }
            Ok((first, count)) => {
                let expected_len = usize::try_from(count)
                    .ok()
                    .and_then(|n| n.checked_mul(record));
                if expected_len != Some(payload.len()) {
                    out.damage = Some(format!(
                        "{at}: payload of {} bytes does not hold {count} patterns of {record} bytes",
                        payload.len()
                    ));
                    out.trailing_bytes = remaining;
                    break;
                }
                if first != out.patterns as u64 {
                    out.damage = Some(format!(
                        "{at}: starts at pattern {first}, expected {}",
                        out.patterns
                    ));
                    out.trailing_bytes = remaining;
                    break;
                }
                if let Some(bad) = payload
                    .chunks_exact(record)
                    .position(|r| r.get(words * 8).is_none_or(|&f| f > 1))
                {
                    out.damage = Some(format!(
                        "{at}: pattern {} has an invalid saturated flag",
                        out.patterns + bad
                    ));
                    out.trailing_bytes = remaining;
                    break;
                }
                decode_records(&payload, words, record, &mut out);
                out.chunks += 1;
                pos += (CHUNK_HEADER_LEN + payload.len()) as u64;
            }
        }
    }
    Ok(out)
}

/// Reads one chunk into `payload`. The outer error is an I/O failure (the read is abandoned);
/// the inner one says why the chunk is not valid, which ends the durable data.
fn read_chunk(
    file: &mut File,
    path: &Path,
    remaining: u64,
    payload: &mut Vec<u8>,
) -> Result<std::result::Result<(u64, u32), String>> {
    if remaining < CHUNK_HEADER_LEN as u64 {
        return Ok(Err(format!(
            "torn chunk header ({remaining} of {CHUNK_HEADER_LEN} bytes)"
        )));
    }
    let mut h = [0u8; CHUNK_HEADER_LEN];
    if let Err(why) = read_or_torn(file, path, &mut h)? {
        return Ok(Err(why));
    }
    if h[0..4] != CHUNK_MAGIC {
        return Ok(Err("bad chunk magic".to_owned()));
    }
    let first = le_u64(&h, 4);
    let count = le_u32(&h, 12);
    let payload_len = le_u64(&h, 16);
    let stored_crc = le_u32(&h, 24);
    let available = remaining - CHUNK_HEADER_LEN as u64;
    // The length is checked against the file before anything is allocated for it.
    let n = match usize::try_from(payload_len) {
        Ok(n) if payload_len <= available => n,
        _ => {
            return Ok(Err(format!(
                "torn payload: header declares {payload_len} bytes, {available} remain"
            )))
        }
    };
    payload.clear();
    payload.resize(n, 0);
    if let Err(why) = read_or_torn(file, path, payload)? {
        return Ok(Err(why));
    }
    if chunk_crc(&h[0..24], payload) != stored_crc {
        return Ok(Err("checksum mismatch".to_owned()));
    }
    Ok(Ok((first, count)))
}

/// `read_exact`, with a file that shrank under the reader reported as a torn chunk rather than
/// as a failure.
fn read_or_torn(
    file: &mut File,
    path: &Path,
    buf: &mut [u8],
) -> Result<std::result::Result<(), String>> {
    match file.read_exact(buf) {
        Ok(()) => Ok(Ok(())),
        Err(e) if e.kind() == ErrorKind::UnexpectedEof => {
            Ok(Err("file ended inside the chunk".to_owned()))
        }
        Err(e) => Err(StorageError::io(path, e)),
    }
}

/// Appends the records of a checked payload to `out`.
fn decode_records(payload: &[u8], words: usize, record: usize, out: &mut ChunkRead) {
    let n = payload.len() / record;
    out.pattern_words.reserve(n * words);
    out.counts.reserve(n * out.bins);
    out.saturated.reserve(n);
    for r in payload.chunks_exact(record) {
        let (w, rest) = r.split_at(words * 8);
        out.pattern_words
            .extend(w.chunks_exact(8).map(|b| le_u64(b, 0)));
        out.saturated.push(rest.first().is_some_and(|&f| f == 1));
        out.counts
            .extend(rest[1..].chunks_exact(4).map(|b| le_u32(b, 0)));
    }
    out.patterns += n;
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// What was written, pattern by pattern, plus the file length after each chunk.
    #[derive(Default)]
    struct Written {
        words: Vec<u64>,
        counts: Vec<u32>,
        saturated: Vec<bool>,
        /// (file length, patterns so far) after each flushed chunk.
        ends: Vec<(u64, usize)>,
    }

    fn pattern(seed: u64, words: usize, bins: usize) -> (Vec<u64>, Vec<u32>, bool) {
        let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let w = (0..words).map(|_| next()).collect();
        let c = (0..bins).map(|_| next() as u32).collect();
        (w, c, next() % 3 == 0)
    }

    fn write_file(dir: &Path, cells: usize, bins: usize, sizes: &[usize]) -> Written {
        let mut wr = ChunkWriter::create(dir, cells, bins).unwrap();
        let words = cells.div_ceil(64);
        let mut out = Written::default();
        let mut n = 0u64;
        for &size in sizes {
            for _ in 0..size {
                let (w, c, s) = pattern(n, words, bins);
                wr.append(&w, &c, s).unwrap();
                out.words.extend_from_slice(&w);
                out.counts.extend_from_slice(&c);
                out.saturated.push(s);
                n += 1;
            }
            assert_eq!(wr.pending(), size);
            assert_eq!(wr.flush().unwrap(), n);
            assert_eq!(wr.pending(), 0);
            let len = std::fs::metadata(dir.join(CHUNK_FILE)).unwrap().len();
            out.ends.push((len, n as usize));
        }
        assert_eq!(wr.durable(), n);
        out
    }

    fn assert_prefix(read: &ChunkRead, w: &Written, chunks: usize) {
        let patterns = if chunks == 0 { 0 } else { w.ends[chunks - 1].1 };
        let words = read.cells.div_ceil(64);
        assert_eq!(read.chunks, chunks);
        assert_eq!(read.patterns, patterns);
        assert_eq!(read.pattern_words, w.words[..patterns * words]);
        assert_eq!(read.counts, w.counts[..patterns * read.bins]);
        assert_eq!(read.saturated, w.saturated[..patterns]);
    }

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let w = write_file(dir.path(), 130, 7, &[1, 5, 3]);
        let read = read_chunks(dir.path()).unwrap();
        assert_eq!((read.cells, read.bins), (130, 7));
        assert_prefix(&read, &w, 3);
        assert_eq!(read.trailing_bytes, 0);
        assert_eq!(read.damage, None);
        // A header-only file is a valid, empty run.
        let empty = tempfile::tempdir().unwrap();
        drop(ChunkWriter::create(empty.path(), 64, 1).unwrap());
        let read = read_chunks(empty.path()).unwrap();
        assert_eq!((read.patterns, read.chunks, read.damage), (0, 0, None));
    }

    #[test]
    fn writer_checks_lengths_and_refuses_to_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let mut wr = ChunkWriter::create(dir.path(), 65, 4).unwrap();
        let e = wr.append(&[0], &[0; 4], false).unwrap_err();
        assert_eq!(e.kind(), "storage-invalid");
        assert!(
            e.to_string().contains("expected 2") && e.to_string().contains("got 1"),
            "{e}"
        );
        let e = wr.append(&[0, 0], &[0; 5], false).unwrap_err();
        assert!(
            e.to_string().contains("expected 4") && e.to_string().contains("got 5"),
            "{e}"
        );
        assert_eq!(wr.pending(), 0);
        assert_eq!(wr.flush().unwrap(), 0);
        assert_eq!(
            std::fs::metadata(wr.path()).unwrap().len(),
            FILE_HEADER_LEN as u64
        );
        let e = ChunkWriter::create(dir.path(), 65, 4).unwrap_err();
        assert_eq!(e.kind(), "storage-io");
        assert_eq!(
            ChunkWriter::create(dir.path(), 0, 4).unwrap_err().kind(),
            "storage-invalid"
        );
        assert_eq!(
            ChunkWriter::create(dir.path(), 4, usize::MAX)
                .unwrap_err()
                .kind(),
            "storage-invalid"
        );
    }

    #[test]
    fn bad_file_headers_are_corrupt() {
        let dir = tempfile::tempdir().unwrap();
        write_file(dir.path(), 10, 3, &[2]);
        let path = dir.path().join(CHUNK_FILE);
        let good = std::fs::read(&path).unwrap();
        for at in 0..FILE_HEADER_LEN {
            let mut bad = good.clone();
            bad[at] ^= 0x40;
            std::fs::write(&path, &bad).unwrap();
            let e = read_chunks(dir.path()).unwrap_err();
            assert_eq!(e.kind(), "storage-corrupt", "byte {at}: {e}");
        }
        std::fs::write(&path, &good[..FILE_HEADER_LEN - 1]).unwrap();
        assert_eq!(
            read_chunks(dir.path()).unwrap_err().kind(),
            "storage-corrupt"
        );
        // A well-formed header with impossible dimensions is refused as well.
        std::fs::write(&path, file_header(0, 3)).unwrap();
        assert_eq!(
            read_chunks(dir.path()).unwrap_err().kind(),
            "storage-corrupt"
        );
        std::fs::write(&path, file_header(u64::MAX, u64::MAX)).unwrap();
        assert_eq!(
            read_chunks(dir.path()).unwrap_err().kind(),
            "storage-corrupt"
        );
        let missing = tempfile::tempdir().unwrap();
        assert_eq!(
            read_chunks(missing.path()).unwrap_err().kind(),
            "storage-io"
        );
    }

    #[test]
    fn non_contiguous_chunk_stops_reading() {
        let dir = tempfile::tempdir().unwrap();
        let w = write_file(dir.path(), 8, 2, &[2, 2]);
        let path = dir.path().join(CHUNK_FILE);
        let mut bytes = std::fs::read(&path).unwrap();
        // Rewrite the second chunk to claim it starts at pattern 5, with a valid checksum.
        let start = w.ends[0].0 as usize;
        bytes[start + 4..start + 12].copy_from_slice(&5u64.to_le_bytes());
        let payload_len = le_u64(&bytes, start + 16) as usize;
        let body = start + CHUNK_HEADER_LEN;
        let crc = chunk_crc(&bytes[start..start + 24], &bytes[body..body + payload_len]);
        bytes[start + 24..start + 28].copy_from_slice(&crc.to_le_bytes());
        std::fs::write(&path, &bytes).unwrap();
        let read = read_chunks(dir.path()).unwrap();
        assert_prefix(&read, &w, 1);
        let damage = read.damage.unwrap();
        assert!(
            damage.contains("chunk 1") && damage.contains("pattern 5"),
            "{damage}"
        );
        assert_eq!(read.trailing_bytes, bytes.len() as u64 - start as u64);
    }

    #[test]
    fn huge_declared_payload_is_not_allocated() {
        let dir = tempfile::tempdir().unwrap();
        let mut bytes = file_header(64, 4).to_vec();
        bytes.extend_from_slice(&CHUNK_MAGIC);
        bytes.extend_from_slice(&0u64.to_le_bytes());
        bytes.extend_from_slice(&u32::MAX.to_le_bytes());
        bytes.extend_from_slice(&(u64::MAX - 3).to_le_bytes());
        bytes.extend_from_slice(&0u32.to_le_bytes());
        std::fs::write(dir.path().join(CHUNK_FILE), &bytes).unwrap();
        let read = read_chunks(dir.path()).unwrap();
        assert_eq!(read.patterns, 0);
        assert!(read.damage.unwrap().contains("torn payload"));
        assert_eq!(read.trailing_bytes, CHUNK_HEADER_LEN as u64);
    }

    /// Cells, bins and chunk sizes small enough to keep each case quick.
    fn layout() -> impl Strategy<Value = (usize, usize, Vec<usize>)> {
        (
            1usize..200,
            1usize..24,
            prop::collection::vec(1usize..6, 1..6),
        )
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn truncation_keeps_exactly_the_complete_chunks(
            (cells, bins, sizes) in layout(),
            cut_frac in 0.0f64..=1.0,
        ) {
            let dir = tempfile::tempdir().unwrap();
            let w = write_file(dir.path(), cells, bins, &sizes);
            let path = dir.path().join(CHUNK_FILE);
            let len = w.ends.last().unwrap().0;
            let header = FILE_HEADER_LEN as u64;
            let cut = header + ((len - header) as f64 * cut_frac) as u64;
            let file = OpenOptions::new().write(true).open(&path).unwrap();
            file.set_len(cut).unwrap();
            drop(file);
            let read = read_chunks(dir.path()).unwrap();
            let complete = w.ends.iter().filter(|(end, _)| *end <= cut).count();
            assert_prefix(&read, &w, complete);
            let good_end = if complete == 0 { header } else { w.ends[complete - 1].0 };
            prop_assert_eq!(read.trailing_bytes, cut - good_end);
            prop_assert_eq!(read.damage.is_some(), cut > good_end);
        }

        #[test]
        fn truncation_inside_the_header_is_corrupt(
            (cells, bins, sizes) in layout(),
            cut in 0u64..FILE_HEADER_LEN as u64,
        ) {
            let dir = tempfile::tempdir().unwrap();
            write_file(dir.path(), cells, bins, &sizes);
            let file = OpenOptions::new().write(true).open(dir.path().join(CHUNK_FILE)).unwrap();
            file.set_len(cut).unwrap();
            drop(file);
            prop_assert_eq!(read_chunks(dir.path()).unwrap_err().kind(), "storage-corrupt");
        }

        #[test]
        fn a_flipped_byte_stops_reading_before_its_chunk(
            (cells, bins, sizes) in layout(),
            chunk_pick in any::<prop::sample::Index>(),
            byte_pick in any::<prop::sample::Index>(),
            mask in 1u8..=255,
        ) {
            let dir = tempfile::tempdir().unwrap();
            let w = write_file(dir.path(), cells, bins, &sizes);
            let path = dir.path().join(CHUNK_FILE);
            let mut bytes = std::fs::read(&path).unwrap();
            let k = chunk_pick.index(w.ends.len());
            let start = if k == 0 { FILE_HEADER_LEN as u64 } else { w.ends[k - 1].0 };
            let end = w.ends[k].0;
            let at = start + byte_pick.index((end - start) as usize) as u64;
            bytes[at as usize] ^= mask;
            std::fs::write(&path, &bytes).unwrap();
            let read = read_chunks(dir.path()).unwrap();
            assert_prefix(&read, &w, k);
            let damage = read.damage.unwrap();
            prop_assert!(damage.starts_with(&format!("chunk {k} at byte {start}:")), "{}", damage);
            prop_assert_eq!(read.trailing_bytes, bytes.len() as u64 - start);
        }

        #[test]
        fn garbage_never_panics(
            with_header in any::<bool>(),
            cells in 1u64..300,
            bins in 1u64..40,
            pieces in prop::collection::vec(
                prop_oneof![
                    prop::collection::vec(any::<u8>(), 0..64),
                    (any::<u64>(), any::<u32>(), 0u64..2048, any::<u32>()).prop_map(
                        |(first, count, len, crc)| {
                            let mut h = CHUNK_MAGIC.to_vec();
                            h.extend_from_slice(&first.to_le_bytes());
                            h.extend_from_slice(&count.to_le_bytes());
                            h.extend_from_slice(&len.to_le_bytes());
                            h.extend_from_slice(&crc.to_le_bytes());
                            h
                        }
                    ),
                ],
                0..12,
            ),
        ) {
            let dir = tempfile::tempdir().unwrap();
            let mut bytes = if with_header { file_header(cells, bins).to_vec() } else { Vec::new() };
            for p in &pieces {
                bytes.extend_from_slice(p);
            }
            std::fs::write(dir.path().join(CHUNK_FILE), &bytes).unwrap();
            match read_chunks(dir.path()) {
                Ok(read) => {
                    prop_assert!(with_header);
                    let words = read.cells.div_ceil(64);
                    prop_assert_eq!(read.pattern_words.len(), read.patterns * words);
                    prop_assert_eq!(read.counts.len(), read.patterns * read.bins);
                    prop_assert_eq!(read.saturated.len(), read.patterns);
                    prop_assert!(read.trailing_bytes <= bytes.len() as u64);
                    prop_assert_eq!(read.damage.is_some(), read.trailing_bytes > 0);
                }
                Err(e) => prop_assert_eq!(e.kind(), "storage-corrupt"),
            }
        }
    }
}
