//! Stage factories by type name, each with its documentation.

use std::collections::BTreeMap;
use std::fmt::{Debug, Write as _};
use std::sync::Arc;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::config::StageParams;
use crate::error::ParamError;
use crate::stage::{CreateCtx, Stage};

/// One parameter in a stage's documentation.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ParamDoc {
    pub name: String,
    /// Type as a user writes it: `string`, `float`, `[string]`, `"octave" | [float]`, ...
    #[serde(rename = "type")]
    pub ty: String,
    /// Default as TOML text; `None` = required.
    pub default: Option<String>,
    pub unit: Option<String>,
    pub doc: String,
}

impl ParamDoc {
    pub fn required(name: &str, ty: &str, doc: &str) -> Self {
        Self {
            name: name.into(),
            ty: ty.into(),
            default: None,
            unit: None,
            doc: doc.into(),
        }
    }

    pub fn optional(name: &str, ty: &str, default: &str, doc: &str) -> Self {
        Self {
            default: Some(default.into()),
            ..Self::required(name, ty, doc)
        }
    }

    #[must_use]
    pub fn unit(mut self, unit: &str) -> Self {
        self.unit = Some(unit.into());
        self
    }
}

/// An input or output port.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PortDoc {
    pub name: String,
    pub doc: String,
}

impl PortDoc {
    pub fn new(name: &str, doc: &str) -> Self {
        Self {
            name: name.into(),
            doc: doc.into(),
        }
    }
}

/// Documentation of a stage type; also what the engine checks parameters and ports against.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StageDoc {
    pub kind: String,
    pub summary: String,
    pub params: Vec<ParamDoc>,
    /// Inputs in order; the last `optional_inputs` of them may be left out.
    pub inputs: Vec<PortDoc>,
    #[serde(default)]
    pub optional_inputs: usize,
    /// Output ports; the first is the one an input `id` without `.port` refers to.
    pub outputs: Vec<PortDoc>,
    /// A `[stages.<id>]` TOML snippet.
    pub example: String,
}

impl StageDoc {
    pub fn port_index(&self, port: Option<&str>) -> Option<usize> {
        match port {
            None => (!self.outputs.is_empty()).then_some(0),
            Some(p) => self.outputs.iter().position(|o| o.name == p),
        }
    }
}

/// Makes stages of one type.
pub trait StageFactory: Send + Sync + Debug {
    fn doc(&self) -> &StageDoc;
    fn create(
        &self,
        params: &StageParams,
        ctx: &CreateCtx,
    ) -> Result<Box<dyn Stage>, Vec<ParamError>>;
}

/// Deserialises a stage's parameter table into its typed `Params` struct; on failure the
/// error carries the path of the offending value.
pub fn parse_params<P: DeserializeOwned>(params: &StageParams) -> Result<P, ParamError> {
    let value = toml::Value::Table(params.table.clone());
    serde_path_to_error::deserialize(value).map_err(|e| {
        let mut path = String::new();
        for seg in e.path() {
            match seg {
                serde_path_to_error::Segment::Seq { index } => {
                    let _ = write!(path, "[{index}]");
                }
                serde_path_to_error::Segment::Map { key } => {
                    if !path.is_empty() {
                        path.push('.');
                    }
                    path.push_str(key);
                }
                _ => {}
            }
        }
        let message = e.into_inner().to_string();
        let message = message.trim().to_owned();
        ParamError::new(path, message)
    })
}

type Constructor<P> =
    dyn Fn(P, &CreateCtx) -> Result<Box<dyn Stage>, Vec<ParamError>> + Send + Sync;

/// A factory from a typed `Params` struct (serde) and a constructor.
pub struct TypedFactory<P> {
    doc: StageDoc,
    make: Box<Constructor<P>>,
}

impl<P> Debug for TypedFactory<P> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "TypedFactory({})", self.doc.kind)
    }
}

impl<P: DeserializeOwned + 'static> TypedFactory<P> {
    pub fn new(
        doc: StageDoc,
        make: impl Fn(P, &CreateCtx) -> Result<Box<dyn Stage>, Vec<ParamError>> + Send + Sync + 'static,
    ) -> Self {
        Self {
            doc,
            make: Box::new(make),
        }
    }
}

impl<P: DeserializeOwned + 'static> StageFactory for TypedFactory<P> {
    fn doc(&self) -> &StageDoc {
        &self.doc
    }

    fn create(
        &self,
        params: &StageParams,
        ctx: &CreateCtx,
    ) -> Result<Box<dyn Stage>, Vec<ParamError>> {
        let p = parse_params::<P>(params).map_err(|e| vec![e])?;
        (self.make)(p, ctx)
    }
}

/// Error when two factories claim one type name.
#[derive(Debug, Clone, thiserror::Error)]
#[error("two stages are registered under the type name `{0}`")]
pub struct DuplicateStage(pub String);

/// All stage types known to a run.
#[derive(Debug, Default, Clone)]
pub struct Registry {
    factories: BTreeMap<String, Arc<dyn StageFactory>>,
    origins: BTreeMap<String, String>,
}

impl Registry {
    pub fn new() -> Self {
        Self::default()
    }

    /// Registers a built-in factory.
    pub fn register(&mut self, factory: impl StageFactory + 'static) -> Result<(), DuplicateStage> {
        self.register_from(Arc::new(factory), "built-in")
    }

    /// Registers a factory from a named origin (`built-in` or a plugin path).
    pub fn register_from(
        &mut self,
        factory: Arc<dyn StageFactory>,
        origin: &str,
    ) -> Result<(), DuplicateStage> {
        let kind = factory.doc().kind.clone();
        if self.factories.contains_key(&kind) {
            return Err(DuplicateStage(kind));
        }
        self.origins.insert(kind.clone(), origin.to_owned());
        self.factories.insert(kind, factory);
        Ok(())
    }

    pub fn get(&self, kind: &str) -> Option<&Arc<dyn StageFactory>> {
        self.factories.get(kind)
    }

    pub fn kinds(&self) -> impl Iterator<Item = &str> {
        self.factories.keys().map(String::as_str)
    }

    pub fn docs(&self) -> impl Iterator<Item = &StageDoc> {
        self.factories.values().map(|f| f.doc())
    }

    /// Where a stage type comes from (`built-in` or a plugin path).
    pub fn origin(&self, kind: &str) -> Option<&str> {
        self.origins.get(kind).map(String::as_str)
    }
}
