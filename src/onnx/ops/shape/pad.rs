use super::super::Registry;
pub(super) fn register(_r: &mut Registry) {}
