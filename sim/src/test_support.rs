//! Fixtures the simulator's unit tests share.

use r3dcgi_drivers::MirrorSet;

/// The `n` by `n` square of mirrors whose top-left mirror is at row `r0`, column `c0`.
pub(crate) fn block(r0: u16, c0: u16, n: u16) -> MirrorSet {
    let mut s = MirrorSet::new();
    for r in r0..r0 + n {
        for c in c0..c0 + n {
            s.push_mirror(r, c);
        }
    }
    s
}
