//! Frame upload: the fewest transfers that put a frame's rows into the DMD SRAM, with the
//! row-pointer trap handled. Each contiguous run of rows starts with one row written by
//! ROWMD 3 (top) or ROWMD 2 + ROWAD; the rest of the run follows with ROWMD 1, which
//! advances the pointer before writing. (Priming the pointer with an empty row cycle instead
//! writes a stale row and shifts the picture by one row.)

use super::Emitter;
use crate::d4100::config::{Config, LoadStrategy};
use crate::d4100::error::D4100Error;
use crate::d4100::registers::{Register, RowMode};
use crate::d4100::transfer::Transfer;
use crate::{DmdFrame, DMD_ROWS, ROW_BYTES};

/// Which rows of a frame to send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowSelection<'a> {
    /// Every row: the only choice when nothing is known about the SRAM contents.
    All,
    /// Rows the frame lights plus rows the previous frame lit (they must be cleared). The
    /// SRAM must hold `previous` (or, with `None`, be all dark, e.g. after
    /// [`clear_all_blocks`](super::clear_all_blocks) or a full upload of a dark frame).
    Used {
        /// The frame last uploaded, if any.
        previous: Option<&'a DmdFrame>,
    },
    /// Exactly these rows (any order, duplicates allowed), e.g. a layout's known row set.
    Only(&'a [usize]),
}

/// Rows between successive sends: 4 with LOAD4 (each row fills four DMD rows), else 1.
pub(crate) fn row_step(config: &Config) -> usize {
    if config.load4 {
        4
    } else {
        1
    }
}

/// The DMD rows `frame_upload` will send, ascending. With LOAD4 these are the first rows of
/// the groups of four, and the frame must repeat every row four times.
pub fn rows_to_send(
    frame: &DmdFrame,
    selection: RowSelection<'_>,
    config: &Config,
) -> Result<Vec<usize>, D4100Error> {
    if config.load4 {
        if selection != RowSelection::All {
            return Err(D4100Error::InvalidArgument {
                reason: "LOAD4 is only defined for whole-frame loads (RowSelection::All)",
            });
        }
        for g in (0..DMD_ROWS).step_by(4) {
            let head = frame.row(g);
            if (g + 1..g + 4).any(|r| frame.row(r) != head) {
                return Err(D4100Error::InvalidArgument {
                    reason: "with LOAD4 every group of four rows must be identical",
                });
            }
        }
        return Ok((0..DMD_ROWS).step_by(4).collect());
    }
    match selection {
        RowSelection::All => Ok((0..DMD_ROWS).collect()),
        RowSelection::Used { previous } => {
            if config.comp_data {
                return Err(D4100Error::InvalidArgument {
                    reason: "with COMPDATA an unsent dark row is not dark on the mirrors; use All",
                });
            }
            let mut used = [false; DMD_ROWS];
            for frame in std::iter::once(frame).chain(previous) {
                for r in frame.rows_in_use() {
                    if let Some(u) = used.get_mut(r) {
                        *u = true;
                    }
                }
            }
            let mut rows: Vec<usize> = (0..DMD_ROWS).filter(|&r| used[r]).collect();
            fill_gaps(&mut rows, usize::from(config.max_gap_fill));
            Ok(rows)
        }
        RowSelection::Only(rows) => {
            let mut wanted = [false; DMD_ROWS];
            for &r in rows {
                *wanted
                    .get_mut(r)
                    .ok_or(D4100Error::RowOutOfRange { row: r })? = true;
            }
            Ok((0..DMD_ROWS).filter(|&r| wanted[r]).collect())
        }
    }
}

/// Adds the rows of every interior gap of at most `max_gap` rows (they are dark in the frame
/// and, by the `Used` contract, in the SRAM, so sending them changes nothing but joins runs).
fn fill_gaps(rows: &mut Vec<usize>, max_gap: usize) {
    if max_gap == 0 {
        return;
    }
    let mut out = Vec::with_capacity(DMD_ROWS);
    for (i, &r) in rows.iter().enumerate() {
        if let Some(&prev) = i.checked_sub(1).and_then(|j| rows.get(j)) {
            if r - prev - 1 <= max_gap {
                out.extend(prev + 1..r);
            }
        }
        out.push(r);
    }
    *rows = out;
}

/// Splits ascending rows into maximal runs (start, length) of rows `step` apart; refuses
/// unsorted, duplicate, misaligned or out-of-range rows.
pub(crate) fn runs(rows: &[usize], step: usize) -> Result<Vec<(usize, usize)>, D4100Error> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    let mut prev: Option<usize> = None;
    for &r in rows {
        if r >= DMD_ROWS {
            return Err(D4100Error::RowOutOfRange { row: r });
        }
        if r % step != 0 || prev.is_some_and(|p| r <= p) {
            return Err(D4100Error::InvalidArgument {
                reason: "rows must be ascending, distinct and aligned to the LOAD4 step",
            });
        }
        match out.last_mut() {
            Some((s, n)) if *s + *n * step == r => *n += 1,
            _ => out.push((r, 1)),
        }
        prev = Some(r);
    }
    Ok(out)
}

/// Puts the row pointer at the start of a run, writing the run's first row on the next cycle.
fn head(e: &mut Emitter, start: usize) {
    if start == 0 {
        e.set(Register::RowMode, RowMode::Top.bits());
    } else {
        e.set(Register::RowMode, RowMode::SetAddress.bits());
        e.set(Register::RowAddress, start as u16);
    }
}

/// Wire bytes of some frame rows, bit order converted.
fn encode_rows(frame: &DmdFrame, rows: impl Iterator<Item = usize>, config: &Config) -> Vec<u8> {
    let mut out = Vec::new();
    for r in rows {
        match frame.row(r) {
            Some(src) => out.extend(src.iter().map(|&b| config.bit_order.convert(b))),
            None => out.extend(std::iter::repeat_n(0, ROW_BYTES)),
        }
    }
    out
}

/// Builds the transfers that write the selected rows of `frame` into the DMD SRAM. The mirrors
/// change only at the next reset ([`global_reset`](super::global_reset) or a block reset).
/// Requires BLKMD = 0 on entry (every sequence here leaves it so) and leaves ROWMD at 1 or 3.
pub fn frame_upload(
    frame: &DmdFrame,
    selection: RowSelection<'_>,
    config: &Config,
) -> Result<Vec<Transfer>, D4100Error> {
    config.validate()?;
    let rows = rows_to_send(frame, selection, config)?;
    let step = row_step(config);
    let runs = runs(&rows, step)?;
    let limit = usize::from(config.rows_per_load);
    let mut e = Emitter::new();
    match config.strategy {
        LoadStrategy::TiLoadData => {
            for (start, len) in runs {
                head(&mut e, start);
                load(
                    &mut e,
                    encode_rows(frame, std::iter::once(start), config),
                    1,
                );
                if len > 1 {
                    e.set(Register::RowMode, RowMode::Increment.bits());
                    let rest: Vec<usize> = (1..len).map(|i| start + i * step).collect();
                    for chunk in rest.chunks(limit) {
                        let data = encode_rows(frame, chunk.iter().copied(), config);
                        load(&mut e, data, chunk.len());
                    }
                }
            }
        }
        LoadStrategy::SharedFifo => {
            // Rows in send order, each tagged with whether it starts a run.
            let tagged: Vec<(usize, bool)> = runs
                .iter()
                .flat_map(|&(s, n)| (0..n).map(move |i| (s + i * step, i == 0)))
                .collect();
            for fill in tagged.chunks(limit) {
                e.clear_fifo();
                e.bulk_rows(encode_rows(frame, fill.iter().map(|&(r, _)| r), config));
                let mut i = 0;
                while let Some(&(first, is_head)) = fill.get(i) {
                    let seg_len = 1 + fill
                        .get(i + 1..)
                        .unwrap_or(&[])
                        .iter()
                        .take_while(|&&(_, h)| !h)
                        .count();
                    if is_head {
                        head(&mut e, first);
                        e.set(Register::NumRows, 1);
                        e.writeblock();
                        if seg_len > 1 {
                            e.set(Register::RowMode, RowMode::Increment.bits());
                            e.set(Register::NumRows, (seg_len - 1) as u16);
                            e.writeblock();
                        }
                    } else {
                        e.set(Register::RowMode, RowMode::Increment.bits());
                        e.set(Register::NumRows, seg_len as u16);
                        e.writeblock();
                    }
                    i += seg_len;
                }
            }
        }
    }
    Ok(e.finish())
}

/// One TI `LoadData`: CLRFIFO, padded bulk, NUMROWS, WRITEBLOCK.
fn load(e: &mut Emitter, data: Vec<u8>, rows: usize) {
    e.clear_fifo();
    e.bulk_rows(data);
    e.set(Register::NumRows, rows as u16);
    e.writeblock();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_split_and_validate() {
        assert_eq!(
            runs(&[0, 1, 2, 5, 7, 8], 1).expect("ok"),
            vec![(0, 3), (5, 1), (7, 2)]
        );
        assert_eq!(runs(&[0, 4, 8, 16], 4).expect("ok"), vec![(0, 3), (16, 1)]);
        assert!(runs(&[3, 2], 1).is_err());
        assert!(runs(&[2, 2], 1).is_err());
        assert!(runs(&[2], 4).is_err());
        assert_eq!(
            runs(&[768], 1).expect_err("range").kind(),
            "invalid-argument"
        );
    }

    #[test]
    fn selections() {
        let mut f = DmdFrame::dark();
        f.set(10, 0, true);
        f.set(11, 5, true);
        let mut prev = DmdFrame::dark();
        prev.set(3, 3, true);
        let c = Config::default();
        assert_eq!(
            rows_to_send(&f, RowSelection::Used { previous: None }, &c).expect("ok"),
            vec![10, 11]
        );
        assert_eq!(
            rows_to_send(
                &f,
                RowSelection::Used {
                    previous: Some(&prev)
                },
                &c
            )
            .expect("ok"),
            vec![3, 10, 11]
        );
        assert_eq!(
            rows_to_send(&f, RowSelection::Only(&[9, 2, 9]), &c).expect("ok"),
            vec![2, 9]
        );
        assert!(rows_to_send(&f, RowSelection::Only(&[800]), &c).is_err());
        assert_eq!(
            rows_to_send(&f, RowSelection::All, &c).expect("ok").len(),
            768
        );
        let comp = Config {
            comp_data: true,
            ..Config::default()
        };
        assert!(rows_to_send(&f, RowSelection::Used { previous: None }, &comp).is_err());
        let l4 = Config {
            load4: true,
            ..Config::default()
        };
        assert!(rows_to_send(&f, RowSelection::All, &l4).is_err());
        assert!(rows_to_send(
            &DmdFrame::dark(),
            RowSelection::Used { previous: None },
            &l4
        )
        .is_err());
        assert_eq!(
            rows_to_send(&DmdFrame::dark(), RowSelection::All, &l4)
                .expect("dark is quad-replicated")
                .len(),
            192
        );
    }

    #[test]
    fn short_gaps_are_filled_when_asked() {
        let mut f = DmdFrame::dark();
        for r in [0, 2, 4, 10, 30] {
            f.set(r, 1, true);
        }
        let c = Config {
            max_gap_fill: 5,
            ..Config::default()
        };
        let sel = RowSelection::Used { previous: None };
        let mut expect: Vec<usize> = (0..=10).collect();
        expect.push(30);
        assert_eq!(rows_to_send(&f, sel, &c).expect("ok"), expect);
        // Only(..) promises nothing about other rows, so it is never widened.
        assert_eq!(
            rows_to_send(&f, RowSelection::Only(&[0, 2]), &c).expect("ok"),
            vec![0, 2]
        );
        let bad = Config {
            max_gap_fill: 767,
            ..Config::default()
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn lsb_first_reverses_each_byte() {
        let mut f = DmdFrame::dark();
        f.set(0, 0, true);
        let c = Config {
            bit_order: crate::d4100::BitOrder::LsbFirst,
            ..Config::default()
        };
        let seq = frame_upload(&f, RowSelection::Only(&[0]), &c).expect("ok");
        let bulk = seq.iter().find_map(Transfer::as_bulk).expect("bulk");
        assert_eq!(bulk.data[0], 0x01);
    }

    #[test]
    fn dark_frame_without_history_sends_nothing() {
        let seq = frame_upload(
            &DmdFrame::dark(),
            RowSelection::Used { previous: None },
            &Config::default(),
        )
        .expect("ok");
        assert!(seq.is_empty());
    }
}
