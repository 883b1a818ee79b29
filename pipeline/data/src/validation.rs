//! The validation table's format.

/// The methods a validation table compares, in the order of its `method` dictionary.
pub const METHODS: [&str; 3] = ["real", "caiac", "random_swap"];

/// The methods of a validation of counterfactuals made by `method` (a baseline's name from
/// the counterfactuals' `caiac.augment.method` metadata; `None`: CAIAC): [`METHODS`] with the
/// counterfactuals' method in the second place.
pub fn methods_for(method: Option<&str>) -> [String; 3] {
    [METHODS[0].to_string(), method.unwrap_or(METHODS[1]).to_string(), METHODS[2].to_string()]
}
