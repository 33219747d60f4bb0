//! Element-wise activations and the ResNet residual join.

use super::{exact, Exec, KernelError};

/// `x = max(x, 0)` in place. NaN stays NaN (as `torch.relu`).
pub fn relu_inplace(x: &mut [f32]) {
    for v in x.iter_mut() {
        // `v < 0` is false for NaN, so NaN passes through like torch.
        if *v < 0.0 {
            *v = 0.0;
        }
    }
}

/// Elements per task of [`add_into`].
const ADD_CHUNK: usize = 1 << 14;

/// `out = a + b` elementwise (lengths must match), in chunks on the host's
/// threads (the split changes nothing: one addition per element).
pub fn add_into(ex: &Exec<'_>, a: &[f32], b: &[f32], out: &mut [f32]) -> Result<(), KernelError> {
    exact("add_into", "a (len of out)", out.len(), a.len())?;
    exact("add_into", "b (len of out)", out.len(), b.len())?;
    ex.for_chunks(out, ADD_CHUNK, &|i, part| {
        let o = i * ADD_CHUNK;
        for ((v, x), y) in part.iter_mut().zip(a.get(o..).unwrap_or(&[])).zip(b.get(o..).unwrap_or(&[])) {
            *v = x + y;
        }
    });
    Ok(())
}

/// `x = x + residual` in place (lengths must match).
pub fn add_inplace(x: &mut [f32], residual: &[f32]) -> Result<(), KernelError> {
    exact("add_inplace", "residual (len of x)", x.len(), residual.len())?;
    for (v, &r) in x.iter_mut().zip(residual) {
        *v += r;
    }
    Ok(())
}

/// `x = relu(x + residual)` in place — the ResNet bottleneck output
/// (lengths must match).
pub fn add_relu_inplace(x: &mut [f32], residual: &[f32]) -> Result<(), KernelError> {
    exact("add_relu_inplace", "residual (len of x)", x.len(), residual.len())?;
    for (v, &r) in x.iter_mut().zip(residual) {
        let s = *v + r;
        *v = if s < 0.0 { 0.0 } else { s };
    }
    Ok(())
}
