//! Loop analysis.
pub fn analyze(_c: &crate::spec::ExperimentConfig) -> Vec<u8> {
    Vec::new()
}
