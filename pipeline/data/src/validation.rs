//! The validation table's format.

/// The methods a validation table compares, in the order of its `method` dictionary.
pub const METHODS: [&str; 3] = ["real", "caiac", "random_swap"];
