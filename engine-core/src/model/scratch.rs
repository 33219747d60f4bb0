//! Named stage scratch carved from one arena.
//!
//! The backbone's, the encoder's, the two-stage selection's and the
//! decoder's temporaries are never live at the same time (every value that
//! crosses a stage lives in its own workspace buffer), so they share one
//! arena as large as the largest stage. Each stage declares its scratch once
//! with [`scratch!`]: `Name<usize>` is its plan (floats per buffer, computed
//! by the stage from the model's shapes), `Name<&mut [f32]>` the buffers
//! carved from the arena in field order.

/// `struct $name<T> { field: T, ... }` with `floats()` and `carve()` on the
/// plan (`$name<usize>`). Fields are the stage's buffers, in carving order.
macro_rules! scratch {
    ($(#[$m:meta])* $vis:vis struct $name:ident { $($(#[$fm:meta])* $f:ident),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
        $vis struct $name<T> { $($(#[$fm])* pub $f: T),+ }

        impl $name<usize> {
            /// Floats of all buffers together.
            pub(crate) fn floats(&self) -> usize {
                0 $(+ self.$f)+
            }

            /// The buffers, consecutive from the start of `arena`. The
            /// workspace's arena holds the largest stage's plan, so every
            /// buffer gets its planned length; were it shorter, the kernels
            /// reading it would name the buffer they found too short.
            #[allow(dead_code)] // not every plan is carved on every path
            pub(crate) fn carve<'a>(&self, arena: &'a mut [f32]) -> $name<&'a mut [f32]> {
                let mut rest = arena;
                $(let $f = $crate::model::scratch::take(&mut rest, self.$f);)+
                $name { $($f),+ }
            }
        }
    };
}
pub(crate) use scratch;

/// The first `len` floats of `rest` (fewer if it is shorter), advancing it.
pub(crate) fn take<'a>(rest: &mut &'a mut [f32], len: usize) -> &'a mut [f32] {
    let r = core::mem::take(rest);
    let (a, b) = r.split_at_mut(len.min(r.len()));
    *rest = b;
    a
}

#[cfg(test)]
mod tests {
    scratch! {
        struct Demo { a, b, c }
    }

    #[test]
    fn carves_consecutive_buffers_in_field_order() {
        let plan = Demo { a: 2, b: 0, c: 3 };
        assert_eq!(plan.floats(), 5);
        let mut arena = [0.0f32, 1.0, 2.0, 3.0, 4.0, 5.0];
        let Demo { a, b, c } = plan.carve(&mut arena);
        assert_eq!((&*a, b.len(), &*c), (&[0.0, 1.0][..], 0, &[2.0, 3.0, 4.0][..]));
        // A short arena gives short buffers (never a panic).
        let mut short = [0.0f32; 3];
        let Demo { a, b: _, c } = plan.carve(&mut short);
        assert_eq!((a.len(), c.len()), (2, 1));
    }
}
