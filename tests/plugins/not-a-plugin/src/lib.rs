//! A shared library that exports nothing sagnac looks for.

/// Something unrelated.
#[unsafe(no_mangle)]
pub extern "C" fn unrelated_answer() -> u32 {
    42
}
