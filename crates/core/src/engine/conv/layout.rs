//! What the row-source conv ([`super::rows`]) and its in-place geometry
//! ([`super::in_place`]) share: the input's memory order and the width of a
//! range of the packed weights' 16-channel panels.

use std::ops::Range;

/// The input's memory order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Order {
    /// `[N, C, H, W]`, contiguous.
    Nchw,
    /// `[N, H, W, C]`, contiguous (an NCHW tensor with channels-last strides).
    Nhwc,
}

/// Output channels of panels `ps` (16 each) of an `m`-channel layer.
pub(super) fn panel_width(m: usize, ps: &Range<usize>) -> usize {
    m.min(ps.end * 16).saturating_sub(ps.start * 16)
}
