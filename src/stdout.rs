//! Writing to standard output without panicking when the reader goes away.
//!
//! `println!` panics on a closed pipe (`sagnac stages | head`); a command-line tool should
//! stop quietly instead, as `cat` does. Every line to stdout goes through [`outln!`].

use std::io::Write;

/// Writes one formatted line to stdout; a closed pipe ends the process quietly with success,
/// any other write error ends it with a message and exit code 1.
pub fn write_line(args: std::fmt::Arguments<'_>) {
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_fmt(args).and_then(|()| out.write_all(b"\n")) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("error: writing to standard output: {e}");
        std::process::exit(1);
    }
}

/// `println!` that survives a closed pipe (see [`write_line`]).
macro_rules! outln {
    () => {
        $crate::stdout::write_line(format_args!(""))
    };
    ($($arg:tt)*) => {
        $crate::stdout::write_line(format_args!($($arg)*))
    };
}
pub(crate) use outln;
