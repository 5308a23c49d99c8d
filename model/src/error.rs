//! Typed errors of the model crate. Shape errors name the tensor and give the
//! expected and actual shapes.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum ModelError {
    #[error("invalid config: {0}")]
    Config(String),
    #[error("tensor `{tensor}` has shape {actual}, expected {expected}")]
    Shape { tensor: String, expected: String, actual: String },
    #[error("invalid input: {0}")]
    Input(String),
    #[error("weights: tensor `{0}` is missing")]
    MissingTensor(String),
    #[error("weights: unexpected tensors {0:?} (not parameters of this model config)")]
    UnexpectedTensors(Vec<String>),
    #[error("duplicate parameter `{0}`")]
    DuplicateParam(String),
    #[error("{context}: {source}")]
    Io { context: String, source: std::io::Error },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T, E = ModelError> = std::result::Result<T, E>;

/// Shape check helper: `expect_shape("batch.latents", t.dims(), &[b, c, f, h, w])`.
pub fn expect_shape(tensor: &str, actual: &[usize], expected: &[usize]) -> Result<()> {
    if actual != expected {
        return Err(ModelError::Shape {
            tensor: tensor.to_string(),
            expected: format!("{expected:?}"),
            actual: format!("{actual:?}"),
        });
    }
    Ok(())
}
