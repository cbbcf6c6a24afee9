//! The `parameters` param of the step stages: names of the step model's parameters (or the
//! step's defaults), each known to the model, none twice, at least one.

use sagnac_engine::ParamError;

/// The names as given (or `defaults`) and the model's parameter of each; the problems go to
/// `errors`, all of them. `known` lists the model's names for the messages.
pub fn parse<P: PartialEq>(
    given: Option<&[String]>,
    defaults: &[&str],
    known: &[&str],
    lookup: impl Fn(&str) -> Option<P>,
    errors: &mut Vec<ParamError>,
) -> (Vec<String>, Vec<P>) {
    let list: Vec<String> = given.map_or_else(
        || defaults.iter().map(|s| (*s).to_owned()).collect(),
        <[String]>::to_vec,
    );
    let mut params = Vec::new();
    for (i, name) in list.iter().enumerate() {
        match lookup(name) {
            Some(q) if params.contains(&q) => errors.push(ParamError::new(
                "parameters",
                format!("`{name}` is listed twice"),
            )),
            Some(q) => params.push(q),
            None => errors.push(ParamError::new(
                "parameters",
                format!(
                    "parameters[{i}] = `{name}` is not one of {}",
                    known.join(", ")
                ),
            )),
        }
    }
    if list.is_empty() {
        errors.push(ParamError::new(
            "parameters",
            "needs at least one parameter",
        ));
    }
    (list, params)
}
