//! PLACEHOLDER (work in progress, not to be merged as is).
use super::{Export, ExportError, Written};

pub(crate) fn write(export: &Export) -> Result<Written, ExportError> {
    Err(ExportError::Input(format!("{}: not yet written", export.config.out.display())))
}
