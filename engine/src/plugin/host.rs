//! The host side: loading plugin libraries, checking them, and wrapping their stages as
//! ordinary [`StageFactory`]s and [`Stage`]s in the [`Registry`].

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::ffi::c_void;
use std::fmt;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use arrow::datatypes::{Schema, SchemaRef};
use arrow::ffi::FFI_ArrowSchema;
use arrow::ffi_stream::FFI_ArrowArrayStream;
use thiserror::Error;

use super::abi::{
    ABI_VERSION, ABI_VERSION_SYMBOL, AbiVersionFn, CreateCtxFfi, PlanHost, PluginDescriptor,
    PluginError, REGISTER_SYMBOL, RawStr, RegisterFn, RunHost, StageVTable, Status,
};
use super::stream::{export_table, import_table};
use super::wire::{PlanInfo, RunInfo, decode_param_errors, decode_plan_error, decode_stage_error};
use crate::config::{PipelineConfig, StageParams};
use crate::diagnostic::{Diagnostic, Diagnostics};
use crate::error::{ParamError, PlanError, StageError};
use crate::exec::check_outputs;
use crate::registry::{Registry, StageDoc, StageFactory};
use crate::stage::{CreateCtx, ExecCtx, Stage, StagePlan};
use crate::table::Table;

/// Why a plugin library cannot be used. All of these are user errors (a wrong path, a library
/// built for another sagnac), reported before any data is read.
#[derive(Debug, Clone, Error)]
pub enum PluginLoadError {
    #[error("plugin file {} does not exist", .0.display())]
    Missing(PathBuf),
    #[error("cannot load plugin {}: {message}", path.display())]
    NotLoadable { path: PathBuf, message: String },
    #[error("{} is not a sagnac plugin: it does not export `{symbol}`", path.display())]
    NotAPlugin { path: PathBuf, symbol: &'static str },
    #[error(
        "plugin {} was built for sagnac plugin ABI version {found}, but this sagnac uses version {expected}; rebuild the plugin against sagnac-engine {}",
        path.display(), env!("CARGO_PKG_VERSION")
    )]
    AbiMismatch {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error("plugin {}: {message}", path.display())]
    Invalid { path: PathBuf, message: String },
    #[error("plugin {} registers stage type `{kind}`, which is already registered by {other}", path.display())]
    Duplicate {
        path: PathBuf,
        kind: String,
        other: String,
    },
}

/// A stage type's vtable inside a loaded library.
#[derive(Clone, Copy)]
struct VTable(&'static StageVTable);

// SAFETY: the ABI requires every function of a plugin to be callable from any thread, and the
// vtable itself is immutable for the life of the process.
unsafe impl Send for VTable {}
// SAFETY: as above.
unsafe impl Sync for VTable {}

/// One stage type of a loaded plugin.
struct PluginStageType {
    doc: StageDoc,
    vtable: VTable,
}

/// A loaded plugin library. Libraries are never unloaded: their code backs every release
/// callback of the data they produced.
pub struct LoadedPlugin {
    /// The canonical path of the library (or a label for in-process descriptors).
    pub path: PathBuf,
    pub name: String,
    pub version: String,
    stages: Vec<PluginStageType>,
}

impl fmt::Debug for LoadedPlugin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LoadedPlugin")
            .field("path", &self.path)
            .field("name", &self.name)
            .field("version", &self.version)
            .field(
                "stages",
                &self.stages.iter().map(|s| &s.doc.kind).collect::<Vec<_>>(),
            )
            .finish()
    }
}

impl LoadedPlugin {
    /// The stage types this plugin provides.
    pub fn kinds(&self) -> impl Iterator<Item = &str> {
        self.stages.iter().map(|s| s.doc.kind.as_str())
    }

    /// Reads a descriptor returned by a plugin's register function.
    ///
    /// # Safety
    /// `desc` must be null or point to a descriptor (and everything it points to) that stays
    /// valid and unchanged for the rest of the process.
    pub unsafe fn from_descriptor(
        path: &Path,
        desc: *const PluginDescriptor,
    ) -> Result<Self, PluginLoadError> {
        let invalid = |message: String| PluginLoadError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        if desc.is_null() {
            return Err(invalid("registration returned no descriptor".into()));
        }
        // SAFETY: non-null and valid for the process by the caller's guarantee.
        let desc: &'static PluginDescriptor = unsafe { &*desc };
        if desc.abi_version != ABI_VERSION {
            return Err(PluginLoadError::AbiMismatch {
                path: path.to_path_buf(),
                found: desc.abi_version,
                expected: ABI_VERSION,
            });
        }
        // SAFETY: the descriptor's texts live as long as it does.
        let text = |t: RawStr, what: &str| -> Result<String, PluginLoadError> {
            unsafe { t.as_str() }
                .map(str::to_owned)
                .map_err(|e| invalid(format!("{what} is not UTF-8: {e}")))
        };
        let name = text(desc.name, "the plugin name")?;
        let version = text(desc.version, "the plugin version")?;
        let error = text(desc.error, "the registration error")?;
        if !error.is_empty() {
            return Err(invalid(error));
        }
        if desc.n_stages > 0 && desc.stages.is_null() {
            return Err(invalid("the stage table is null".into()));
        }
        let vtables: &'static [StageVTable] = if desc.n_stages == 0 {
            &[]
        } else {
            // SAFETY: `n_stages` vtables at `stages`, valid for the process.
            unsafe { std::slice::from_raw_parts(desc.stages, desc.n_stages) }
        };
        let mut stages: Vec<PluginStageType> = Vec::with_capacity(vtables.len());
        for vt in vtables {
            let kind = text(vt.kind, "a stage type name")?;
            let doc_json = text(vt.doc_json, &format!("the documentation of `{kind}`"))?;
            let doc: StageDoc = serde_json::from_str(&doc_json).map_err(|e| {
                invalid(format!(
                    "the documentation of stage type `{kind}` is not valid: {e}"
                ))
            })?;
            if doc.kind != kind {
                return Err(invalid(format!(
                    "stage type `{kind}` documents itself as `{}`",
                    doc.kind
                )));
            }
            if stages.iter().any(|s| s.doc.kind == kind) {
                return Err(PluginLoadError::Duplicate {
                    path: path.to_path_buf(),
                    kind,
                    other: "the same plugin".into(),
                });
            }
            stages.push(PluginStageType {
                doc,
                vtable: VTable(vt),
            });
        }
        Ok(Self {
            path: path.to_path_buf(),
            name,
            version,
            stages,
        })
    }

    /// `plugin `name` version (path)`, for messages.
    fn label(&self) -> String {
        format!(
            "plugin `{}` {} ({})",
            self.name,
            self.version,
            self.path.display()
        )
    }
}

/// Libraries loaded so far, by canonical path: each is opened once per process.
static LOADED: Mutex<BTreeMap<PathBuf, Arc<LoadedPlugin>>> = Mutex::new(BTreeMap::new());

/// Opens a plugin library (once per process) and reads its stage types.
pub fn load(path: &Path) -> Result<Arc<LoadedPlugin>, PluginLoadError> {
    if !path.is_file() {
        return Err(PluginLoadError::Missing(path.to_path_buf()));
    }
    let canonical = path
        .canonicalize()
        .map_err(|e| PluginLoadError::NotLoadable {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    let mut loaded = LOADED
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    if let Some(p) = loaded.get(&canonical) {
        return Ok(p.clone());
    }
    let plugin = Arc::new(open(&canonical)?);
    loaded.insert(canonical, plugin.clone());
    Ok(plugin)
}

fn open(path: &Path) -> Result<LoadedPlugin, PluginLoadError> {
    // SAFETY: loading a library runs its initialisers; a plugin is code the user chose to run.
    let lib =
        unsafe { libloading::Library::new(path) }.map_err(|e| PluginLoadError::NotLoadable {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    let not_a_plugin = |symbol| PluginLoadError::NotAPlugin {
        path: path.to_path_buf(),
        symbol,
    };
    // SAFETY: the symbol is declared by the ABI with this signature.
    let version_fn = unsafe { lib.get::<AbiVersionFn>(ABI_VERSION_SYMBOL) }
        .map_err(|_| not_a_plugin(ABI_VERSION_SYMBOL))?;
    // SAFETY: the ABI's first function takes nothing and returns a number.
    let found = unsafe { version_fn() };
    if found != ABI_VERSION {
        return Err(PluginLoadError::AbiMismatch {
            path: path.to_path_buf(),
            found,
            expected: ABI_VERSION,
        });
    }
    // SAFETY: same version, so the symbol has the signature of this ABI.
    let register = unsafe { lib.get::<RegisterFn>(REGISTER_SYMBOL) }
        .map_err(|_| not_a_plugin(REGISTER_SYMBOL))?;
    // SAFETY: the register function of this ABI version; it catches its own panics.
    let desc = unsafe { register(ABI_VERSION) };
    // Never unloaded: the descriptor, stage code and release callbacks live in the library.
    std::mem::forget(lib);
    // SAFETY: the ABI promises the descriptor lives as long as the (never unloaded) library.
    unsafe { LoadedPlugin::from_descriptor(path, desc) }
}

/// Registers every stage type of a plugin. Registering the same library twice is a no-op; a
/// type name that another library or a built-in already uses is an error, and then nothing of
/// the plugin is registered.
pub fn register_plugin(
    registry: &mut Registry,
    plugin: &Arc<LoadedPlugin>,
) -> Result<(), PluginLoadError> {
    let origin = plugin.path.display().to_string();
    let mut new = Vec::new();
    for (index, st) in plugin.stages.iter().enumerate() {
        match registry.origin(&st.doc.kind) {
            Some(o) if o == origin => {}
            Some(other) => {
                return Err(PluginLoadError::Duplicate {
                    path: plugin.path.clone(),
                    kind: st.doc.kind.clone(),
                    other: if other == "built-in" {
                        "a built-in stage".into()
                    } else {
                        other.to_owned()
                    },
                });
            }
            None => new.push(index),
        }
    }
    for index in new {
        let factory = PluginFactory {
            plugin: plugin.clone(),
            index,
        };
        registry
            .register_from(Arc::new(factory), &origin)
            .expect("checked above");
    }
    Ok(())
}

/// Loads a plugin library and registers its stages.
pub fn load_into(registry: &mut Registry, path: &Path) -> Result<(), PluginLoadError> {
    let plugin = load(path)?;
    register_plugin(registry, &plugin)
}

/// The registry with the plugins a pipeline names in `[plugins] paths` added; errors point at
/// the path in the pipeline file.
pub fn with_pipeline_plugins<'a>(
    registry: &'a Registry,
    config: &PipelineConfig,
) -> Result<Cow<'a, Registry>, Diagnostics> {
    if config.plugins.is_empty() {
        return Ok(Cow::Borrowed(registry));
    }
    let mut reg = registry.clone();
    let mut errors = Vec::new();
    for (path, span) in &config.plugins {
        if let Err(e) = load_into(&mut reg, path) {
            errors.push(Diagnostic::new(e.to_string()).at(&config.source, span.clone()));
        }
    }
    if errors.is_empty() {
        Ok(Cow::Owned(reg))
    } else {
        Err(Diagnostics(errors))
    }
}

/// A plugin's stage type as a factory.
struct PluginFactory {
    plugin: Arc<LoadedPlugin>,
    index: usize,
}

impl fmt::Debug for PluginFactory {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "PluginFactory({} from {})",
            self.doc().kind,
            self.plugin.label()
        )
    }
}

/// An error a plugin call returned, read and freed.
struct CallError {
    status: Status,
    text: String,
}

impl PluginFactory {
    fn vtable(&self) -> &'static StageVTable {
        self.plugin.stages[self.index].vtable.0
    }
}

/// Reads and frees a plugin's error.
///
/// # Safety
/// `error` must be null or an error allocated by the plugin that owns `vt`, not yet freed.
unsafe fn take_error(vt: &StageVTable, status: Status, error: *mut PluginError) -> CallError {
    if error.is_null() {
        return CallError {
            status,
            text: "no error message".into(),
        };
    }
    // SAFETY: a live error of this plugin; its text lives until `free_error`.
    let text = unsafe { (*error).message.as_str() }
        .map_or_else(|e| format!("(error text is not UTF-8: {e})"), str::to_owned);
    // SAFETY: freed once, by the plugin that allocated it.
    unsafe { (vt.free_error)(error) };
    CallError { status, text }
}

impl StageFactory for PluginFactory {
    fn doc(&self) -> &StageDoc {
        &self.plugin.stages[self.index].doc
    }

    fn create(
        &self,
        params: &StageParams,
        ctx: &CreateCtx,
    ) -> Result<Box<dyn Stage>, Vec<ParamError>> {
        let kind = &self.doc().kind;
        let text = toml::to_string(&params.table).map_err(|e| {
            vec![ParamError::new(
                "",
                format!("cannot pass the parameters on: {e}"),
            )]
        })?;
        let dir = ctx.pipeline_dir.to_string_lossy();
        let ffi_ctx = CreateCtxFfi {
            offline: u8::from(ctx.offline),
            pipeline_dir: RawStr::new(&dir),
        };
        let vt = self.vtable();
        let mut stage: *mut c_void = std::ptr::null_mut();
        let mut error: *mut PluginError = std::ptr::null_mut();
        // SAFETY: valid pointers for the call; the plugin catches its panics.
        let status = unsafe {
            (vt.create)(
                vt.factory,
                RawStr::new(&text),
                &raw const ffi_ctx,
                &raw mut stage,
                &raw mut error,
            )
        };
        if status == Status::OK && !stage.is_null() {
            return Ok(Box::new(PluginStage {
                plugin: self.plugin.clone(),
                index: self.index,
                stage,
            }));
        }
        // SAFETY: an error of this plugin, freed once.
        let e = unsafe { take_error(vt, status, error) };
        Err(match e.status {
            Status::ERROR => decode_param_errors(&e.text),
            _ => vec![ParamError::new(
                "",
                failure_text(&self.plugin, kind, "create", &e),
            )],
        })
    }
}

/// The message of a panic or broken call, naming plugin and stage type.
fn failure_text(plugin: &LoadedPlugin, kind: &str, call: &str, e: &CallError) -> String {
    let what = if e.status == Status::PANIC {
        "panicked"
    } else {
        "failed"
    };
    format!(
        "{} {what} in `{call}` of stage type `{kind}`: {}",
        plugin.label(),
        e.text
    )
}

/// A stage instance living in a plugin.
struct PluginStage {
    plugin: Arc<LoadedPlugin>,
    index: usize,
    stage: *mut c_void,
}

// SAFETY: the ABI requires a plugin stage to be usable from any thread and concurrently (the SDK
// stores a `Box<dyn Stage>`, which is `Send + Sync`).
unsafe impl Send for PluginStage {}
// SAFETY: as above.
unsafe impl Sync for PluginStage {}

impl fmt::Debug for PluginStage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "PluginStage({} from {})",
            self.kind(),
            self.plugin.label()
        )
    }
}

impl Drop for PluginStage {
    fn drop(&mut self) {
        // SAFETY: made by this plugin's `create`, destroyed once.
        unsafe { (self.vtable().destroy)(self.stage) };
    }
}

unsafe extern "C" fn plan_info(host: *mut c_void, json: RawStr) {
    let _ = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: `host` is the slot `PluginStage::plan` passed; the text is valid for the call.
        let slot = unsafe { &*host.cast::<Mutex<Option<String>>>() };
        if let Ok(text) = unsafe { json.as_str() } {
            *slot
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner) = Some(text.to_owned());
        }
    }));
}

unsafe extern "C" fn run_warn(host: *mut c_void, text: RawStr) {
    let _ = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: `host` is the `ExecCtx` `PluginStage::run` passed; the text is valid for the call.
        let ctx = unsafe { &*host.cast::<ExecCtx<'_>>() };
        if let Ok(text) = unsafe { text.as_str() } {
            ctx.warnings
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .push(text.to_owned());
        }
    }));
}

unsafe extern "C" fn run_stage_file(host: *mut c_void, tmp: RawStr, target: RawStr) {
    let _ = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: as in `run_warn`.
        let ctx = unsafe { &*host.cast::<ExecCtx<'_>>() };
        if let (Ok(tmp), Ok(target)) = unsafe { (tmp.as_str(), target.as_str()) } {
            ctx.staged
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .push((PathBuf::from(tmp), PathBuf::from(target)));
        }
    }));
}

impl PluginStage {
    fn vtable(&self) -> &'static StageVTable {
        self.plugin.stages[self.index].vtable.0
    }

    fn doc(&self) -> &StageDoc {
        &self.plugin.stages[self.index].doc
    }

    fn kind(&self) -> &str {
        &self.doc().kind
    }

    /// The plugin's plan, with panics and broken calls as messages naming plugin and stage.
    fn plan_inner(&self, inputs: &[SchemaRef]) -> Result<StagePlan, Result<PlanError, String>> {
        let vt = self.vtable();
        let ffi_inputs = inputs
            .iter()
            .map(|s| FFI_ArrowSchema::try_from(s.as_ref()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| Err(format!("cannot export an input schema: {e}")))?;
        let n_out = self.doc().outputs.len();
        let mut outputs: Vec<FFI_ArrowSchema> =
            (0..n_out).map(|_| FFI_ArrowSchema::empty()).collect();
        let info: Mutex<Option<String>> = Mutex::new(None);
        let host = PlanHost {
            host: (&raw const info).cast_mut().cast::<c_void>(),
            plan_info,
        };
        let mut error: *mut PluginError = std::ptr::null_mut();
        // SAFETY: valid pointers and counts for the call; the plugin catches its panics.
        let status = unsafe {
            (vt.plan)(
                self.stage,
                ffi_inputs.as_ptr(),
                ffi_inputs.len(),
                outputs.as_mut_ptr(),
                n_out,
                &raw const host,
                &raw mut error,
            )
        };
        if status != Status::OK {
            // SAFETY: an error of this plugin, freed once.
            let e = unsafe { take_error(vt, status, error) };
            return Err(match e.status {
                Status::ERROR => Ok(decode_plan_error(&e.text)),
                _ => Err(failure_text(&self.plugin, self.kind(), "plan", &e)),
            });
        }
        let broken = |message: String| {
            Err(format!(
                "{} broke the ABI in `plan` of stage type `{}`: {message}",
                self.plugin.label(),
                self.kind()
            ))
        };
        let mut schemas = Vec::with_capacity(n_out);
        for (port, s) in outputs.iter().enumerate() {
            if s.release().is_none() {
                return Err(broken(format!("output schema {port} was not set")));
            }
            match Schema::try_from(s) {
                Ok(schema) => schemas.push(Arc::new(schema)),
                Err(e) => return Err(broken(format!("output schema {port}: {e}"))),
            }
        }
        let mut plan = StagePlan::new(schemas);
        let info = info
            .into_inner()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        match info.map(|t| serde_json::from_str::<PlanInfo>(&t)) {
            Some(Ok(i)) => i.apply(&mut plan),
            Some(Err(e)) => return Err(broken(format!("plan details: {e}"))),
            None => return Err(broken("no plan details".into())),
        }
        Ok(plan)
    }
}

impl Stage for PluginStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        self.plan_inner(inputs)
            .map_err(|e| e.unwrap_or_else(PlanError::invalid))
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let vt = self.vtable();
        let n_out = self.doc().outputs.len();
        let mut streams: Vec<FFI_ArrowArrayStream> = inputs.iter().map(export_table).collect();
        let mut outputs: Vec<FFI_ArrowArrayStream> =
            (0..n_out).map(|_| FFI_ArrowArrayStream::empty()).collect();
        let info = RunInfo {
            stage_id: ctx.stage_id.to_owned(),
            batch_rows: ctx.batch_rows,
            demand: ctx.demand.clone(),
            protected: ctx.protected.to_vec(),
        };
        let json = serde_json::to_string(&info).expect("plain data serialises");
        let host = RunHost {
            host: std::ptr::from_ref(ctx).cast_mut().cast::<c_void>(),
            ctx_json: RawStr::new(&json),
            warn: run_warn,
            stage_file: run_stage_file,
        };
        let mut error: *mut PluginError = std::ptr::null_mut();
        // SAFETY: valid pointers and counts for the call; input streams are the plugin's to
        // take, output slots are released streams; the plugin catches its panics.
        let status = unsafe {
            (vt.run)(
                self.stage,
                streams.as_mut_ptr(),
                streams.len(),
                outputs.as_mut_ptr(),
                n_out,
                &raw const host,
                &raw mut error,
            )
        };
        drop(streams);
        if status != Status::OK {
            // SAFETY: an error of this plugin, freed once.
            let e = unsafe { take_error(vt, status, error) };
            return Err(match e.status {
                Status::ERROR => StageError::Data(decode_stage_error(&e.text)),
                _ => StageError::Internal(failure_text(&self.plugin, self.kind(), "run", &e)),
            });
        }
        let broken = |message: String| {
            StageError::Internal(format!(
                "{}, stage type `{}`: {message}",
                self.plugin.label(),
                self.kind()
            ))
        };
        let mut tables = Vec::with_capacity(n_out);
        for (port, s) in outputs.into_iter().enumerate() {
            if s.release().is_none() {
                return Err(broken(format!("output {port} was not set")));
            }
            tables.push(import_table(s).map_err(|e| broken(format!("output {port}: {e}")))?);
        }
        // The plugin's own plan for exactly these inputs is the contract its outputs must keep.
        let schemas: Vec<SchemaRef> = inputs.iter().map(|t| t.schema().clone()).collect();
        let plan = self.plan_inner(&schemas).map_err(|e| {
            broken(format!(
                "planning again at run time failed: {}",
                e.map_or_else(|s| s, |p| p.to_string())
            ))
        })?;
        let ports: Vec<String> = self.doc().outputs.iter().map(|p| p.name.clone()).collect();
        check_outputs(&plan.outputs, &ports, &ctx.demand, &tables)
            .map_err(|m| broken(format!("the output breaks the plugin's own plan: {m}")))?;
        Ok(tables)
    }
}
