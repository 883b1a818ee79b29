//! Whose fault a failure is. Every stage's error type says whether the user can fix it (bad
//! input, a wrong flag, a table of the wrong kind: exit code 2) or whether it is ours (a bug,
//! an internal library failure: exit code 1). The command-line program and the job runner both
//! map errors to exit codes through [`Blame::exit_code`], so the two never disagree.

/// Who has to act on a failure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Blame {
    /// Bad input or configuration: the message says what to change. Exit code 2.
    User,
    /// A failure of ours or of a library we call. Exit code 1.
    Internal,
}

impl Blame {
    /// The process exit code for a failure of this kind.
    pub fn exit_code(self) -> i32 {
        match self {
            Blame::User => 2,
            Blame::Internal => 1,
        }
    }
}

/// An error that knows whose fault it is.
pub trait Blamed: std::error::Error {
    fn blame(&self) -> Blame;
}

/// Implements [`Blamed`] for an error enum: the listed variants are the user's, every other
/// variant is `Internal`, and `Table`/`Model`-style wrapped errors defer to the wrapped error.
#[macro_export]
macro_rules! blame {
    ($ty:ty { user: [$($user:ident),*], wrapped: [$($wrapped:ident),*] }) => {
        impl $crate::error::Blamed for $ty {
            #[allow(unreachable_patterns)]
            fn blame(&self) -> $crate::error::Blame {
                match self {
                    $(Self::$user(..) => $crate::error::Blame::User,)*
                    $(Self::$wrapped(e) => $crate::error::Blamed::blame(e),)*
                    _ => $crate::error::Blame::Internal,
                }
            }
        }
    };
}

/// A libtorch error message without the C++ stack frames libtorch appends ("Exception raised
/// from ... frame #0: ..."): the first lines say what went wrong, the frames only help us.
pub fn torch_message(e: &tch::TchError) -> String {
    let text = e.to_string();
    let cut = ["\nException raised from", "\nframe #"].iter().filter_map(|m| text.find(m)).min().unwrap_or(text.len());
    text[..cut].trim_end().to_string()
}

/// Returns early with the error variant `$variant` holding the formatted message unless the
/// condition holds: one line per check (as polars' `polars_ensure!`). The variant is converted
/// with `Into`, so a stage's `Config(String)` variant serves a function returning that stage's
/// error or any error it converts into.
///
/// `ensure!(rows > 0, PolicyError::Config, "{}: the transitions table is empty", dir.display())`
#[macro_export]
macro_rules! ensure {
    ($cond:expr, $variant:path, $($fmt:tt)+) => {
        if !$cond {
            return Err($variant(format!($($fmt)+)).into());
        }
    };
}

/// Returns early with the error variant `$variant` holding the formatted message (as polars'
/// `polars_bail!`).
#[macro_export]
macro_rules! bail {
    ($variant:path, $($fmt:tt)+) => {
        return Err($variant(format!($($fmt)+)).into())
    };
}

/// A [`TableError::Invalid`](crate::table::TableError::Invalid) naming the file and what
/// is wrong with it: `invalid!(path, "column `{name}` is not a list of strings")`.
#[macro_export]
macro_rules! invalid {
    ($path:expr, $($fmt:tt)+) => {
        $crate::table::TableError::Invalid { path: ::std::path::PathBuf::from($path), message: format!($($fmt)+) }
    };
}
