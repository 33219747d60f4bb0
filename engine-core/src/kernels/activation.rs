//! Element-wise activations and the ResNet residual join.

use super::{exact, KernelError};

/// `x = max(x, 0)` in place. NaN stays NaN (as `torch.relu`).
pub fn relu_inplace(x: &mut [f32]) {
    for v in x.iter_mut() {
        // `v < 0` is false for NaN, so NaN passes through like torch.
        if *v < 0.0 {
            *v = 0.0;
        }
    }
}

/// `x = x + residual` in place (lengths must match).
pub fn add_inplace(x: &mut [f32], residual: &[f32]) -> Result<(), KernelError> {
    exact(
        "add_inplace",
        "residual (len of x)",
        x.len(),
        residual.len(),
    )?;
    for (v, &r) in x.iter_mut().zip(residual) {
        *v += r;
    }
    Ok(())
}

/// `x = relu(x + residual)` in place — the ResNet bottleneck output
/// (lengths must match).
pub fn add_relu_inplace(x: &mut [f32], residual: &[f32]) -> Result<(), KernelError> {
    exact(
        "add_relu_inplace",
        "residual (len of x)",
        x.len(),
        residual.len(),
    )?;
    for (v, &r) in x.iter_mut().zip(residual) {
        let s = *v + r;
        *v = if s < 0.0 { 0.0 } else { s };
    }
    Ok(())
}
