//! The plugin side of the ABI: turns ordinary [`StageFactory`]s (the same `Stage` trait and
//! [`crate::TypedFactory`] as built-in stages) into the C descriptor. Plugin authors call
//! [`crate::export_plugin!`] and write no `unsafe` themselves.

use std::any::Any;
use std::cell::{Cell, RefCell};
use std::ffi::c_void;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use std::sync::{Arc, Once, OnceLock};

use arrow::datatypes::{Schema, SchemaRef};
use arrow::ffi::FFI_ArrowSchema;
use arrow::ffi_stream::FFI_ArrowArrayStream;

use super::abi::{
    ABI_VERSION, CreateCtxFfi, PlanHost, PluginDescriptor, PluginError, RawStr, RunHost,
    StageVTable, Status,
};
use super::stream::{export_table, import_table};
use super::wire::{PlanInfo, RunInfo, encode_param_errors, encode_plan_error, encode_stage_error};
use crate::config::StageParams;
use crate::registry::StageFactory;
use crate::stage::{CreateCtx, CtxSinks, ExecCtx, Stage};
use crate::table::Table;

/// Everything a registered plugin keeps alive for the life of the process. Only the macro
/// [`crate::export_plugin!`] names this type.
#[derive(Debug)]
pub struct Registration {
    // Owned only so that the pointers in `descriptor` stay valid.
    #[allow(dead_code)]
    factories: Vec<Box<dyn StageFactory>>,
    texts: Vec<String>,
    #[allow(dead_code)]
    vtables: Vec<StageVTable>,
    descriptor: PluginDescriptor,
}

// SAFETY: the raw pointers in the descriptor point into `factories`, `texts` and `vtables`,
// which are never mutated after construction; factories are `Send + Sync`.
unsafe impl Send for Registration {}
// SAFETY: as above; the registration is read-only once built.
unsafe impl Sync for Registration {}

/// Builds (once) and returns the plugin's descriptor. Called by the macro's
/// `sagnac_plugin_register`; never panics.
pub fn register(
    cell: &'static OnceLock<Registration>,
    name: &'static str,
    version: &'static str,
    factories: fn() -> Vec<Box<dyn StageFactory>>,
) -> *const PluginDescriptor {
    install_panic_hook();
    let reg =
        cell.get_or_init(
            || match catch_unwind(factories).map_err(|p| panic_message(p.as_ref())) {
                Ok(f) => build(f, name, version),
                Err(msg) => failed(name, version, format!("panicked while registering: {msg}")),
            },
        );
    &raw const reg.descriptor
}

fn failed(name: &'static str, version: &'static str, message: String) -> Registration {
    let mut reg = Registration {
        factories: Vec::new(),
        texts: vec![message],
        vtables: Vec::new(),
        descriptor: descriptor(name, version),
    };
    reg.descriptor.error = RawStr::new(&reg.texts[0]);
    reg
}

fn descriptor(name: &'static str, version: &'static str) -> PluginDescriptor {
    PluginDescriptor {
        abi_version: ABI_VERSION,
        name: RawStr::new(name),
        version: RawStr::new(version),
        error: RawStr::empty(),
        stages: std::ptr::null(),
        n_stages: 0,
    }
}

fn build(
    factories: Vec<Box<dyn StageFactory>>,
    name: &'static str,
    version: &'static str,
) -> Registration {
    let mut texts = Vec::with_capacity(factories.len());
    for f in &factories {
        match serde_json::to_string(f.doc()) {
            Ok(json) => texts.push(json),
            Err(e) => {
                return failed(
                    name,
                    version,
                    format!("documentation of `{}` is not JSON: {e}", f.doc().kind),
                );
            }
        }
    }
    // The strings and boxes do not move when the vectors that own them move, so the pointers
    // taken here stay valid inside the registration.
    let vtables: Vec<StageVTable> = factories
        .iter()
        .zip(&texts)
        .map(|(f, doc)| StageVTable {
            factory: std::ptr::from_ref(f).cast::<c_void>(),
            kind: RawStr::new(&f.doc().kind),
            doc_json: RawStr::new(doc),
            create: create_stage,
            plan: plan_stage,
            run: run_stage,
            destroy: destroy_stage,
            free_error,
        })
        .collect();
    let mut descriptor = descriptor(name, version);
    descriptor.stages = vtables.as_ptr();
    descriptor.n_stages = vtables.len();
    Registration {
        factories,
        texts,
        vtables,
        descriptor,
    }
}

/// The text of a panic payload.
pub(crate) fn panic_message(payload: &(dyn Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".to_owned())
}

thread_local! {
    /// True while this thread is inside an exported call, whose panics become errors.
    static IN_CALL: Cell<bool> = const { Cell::new(false) };
    /// Where the last caught panic happened.
    static PANIC_LOCATION: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// A panic inside an exported call is reported in the call's error, with its location, instead
/// of being printed by the panic hook; panics elsewhere go to the previous hook as before.
fn install_panic_hook() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if IN_CALL.with(Cell::get) {
                let at = info.location().map(ToString::to_string);
                PANIC_LOCATION.with(|l| *l.borrow_mut() = at);
            } else {
                previous(info);
            }
        }));
    });
}

/// A failed call: the status and its text.
type Failure = (Status, String);

fn bad_call(message: impl Into<String>) -> Failure {
    (Status::BAD_CALL, message.into())
}

/// Runs `body`, turning an error or a panic into a status and an allocated error.
fn guarded(out_error: *mut *mut PluginError, body: impl FnOnce() -> Result<(), Failure>) -> Status {
    let was_in_call = IN_CALL.with(|c| c.replace(true));
    let outcome = catch_unwind(AssertUnwindSafe(body));
    IN_CALL.with(|c| c.set(was_in_call));
    let (status, text) = match outcome {
        Ok(Ok(())) => return Status::OK,
        Ok(Err(failure)) => failure,
        Err(payload) => {
            let message = panic_message(payload.as_ref());
            match PANIC_LOCATION.with(|l| l.borrow_mut().take()) {
                Some(at) => (Status::PANIC, format!("{message} (at {at})")),
                None => (Status::PANIC, message),
            }
        }
    };
    if !out_error.is_null() {
        let text: Box<str> = text.into_boxed_str();
        let message = RawStr {
            ptr: text.as_ptr(),
            len: text.len(),
        };
        std::mem::forget(text);
        let error = Box::into_raw(Box::new(PluginError { message }));
        // SAFETY: the host passes a valid pointer to write the error to (checked non-null).
        unsafe { out_error.write(error) };
    }
    status
}

/// Reads borrowed host text.
///
/// # Safety
/// `text` must be valid for the duration of the current call.
unsafe fn host_str<'a>(text: RawStr, what: &str) -> Result<&'a str, Failure> {
    // SAFETY: forwarded from the caller.
    unsafe { text.as_str() }.map_err(|e| bad_call(format!("{what} is not UTF-8: {e}")))
}

unsafe extern "C" fn create_stage(
    factory: *const c_void,
    params_toml: RawStr,
    ctx: *const CreateCtxFfi,
    out_stage: *mut *mut c_void,
    out_error: *mut *mut PluginError,
) -> Status {
    guarded(out_error, || {
        if factory.is_null() || ctx.is_null() || out_stage.is_null() {
            return Err(bad_call("create: null pointer"));
        }
        // SAFETY: `factory` is the pointer this plugin put in the vtable; it points into the
        // registration, which lives for the process.
        let factory = unsafe { &*factory.cast::<Box<dyn StageFactory>>() };
        // SAFETY: the host's context is valid for the call.
        let ctx = unsafe { &*ctx };
        // SAFETY: host text is valid for the call.
        let text = unsafe { host_str(params_toml, "params")? };
        let dir = unsafe { host_str(ctx.pipeline_dir, "pipeline_dir")? };
        let table: toml::Table = text
            .parse()
            .map_err(|e| bad_call(format!("params are not a TOML table: {e}")))?;
        let create_ctx = CreateCtx {
            offline: ctx.offline != 0,
            pipeline_dir: PathBuf::from(dir),
        };
        let stage = factory
            .create(&StageParams::from_table(table), &create_ctx)
            .map_err(|errors| (Status::ERROR, encode_param_errors(&errors)))?;
        let stage: *mut Box<dyn Stage> = Box::into_raw(Box::new(stage));
        // SAFETY: checked non-null; the host reads it after the call.
        unsafe { out_stage.write(stage.cast::<c_void>()) };
        Ok(())
    })
}

/// The stage behind an opaque pointer made by `create_stage`.
///
/// # Safety
/// `stage` must come from `create_stage` and not be destroyed yet.
unsafe fn stage_ref<'a>(stage: *const c_void) -> Result<&'a dyn Stage, Failure> {
    if stage.is_null() {
        return Err(bad_call("null stage"));
    }
    // SAFETY: forwarded from the caller.
    Ok(unsafe { &**stage.cast::<Box<dyn Stage>>() })
}

unsafe extern "C" fn plan_stage(
    stage: *const c_void,
    inputs: *const FFI_ArrowSchema,
    n_inputs: usize,
    outputs: *mut FFI_ArrowSchema,
    n_outputs: usize,
    host: *const PlanHost,
    out_error: *mut *mut PluginError,
) -> Status {
    guarded(out_error, || {
        // SAFETY: the host passes a live stage.
        let stage = unsafe { stage_ref(stage)? };
        if host.is_null()
            || (n_inputs > 0 && inputs.is_null())
            || (n_outputs > 0 && outputs.is_null())
        {
            return Err(bad_call("plan: null pointer"));
        }
        let mut schemas: Vec<SchemaRef> = Vec::with_capacity(n_inputs);
        for i in 0..n_inputs {
            // SAFETY: the host passes `n_inputs` valid schemas, borrowed for the call.
            let ffi = unsafe { &*inputs.add(i) };
            let schema = Schema::try_from(ffi)
                .map_err(|e| bad_call(format!("input schema {i} cannot be read: {e}")))?;
            schemas.push(Arc::new(schema));
        }
        let plan = stage
            .plan(&schemas)
            .map_err(|e| (Status::ERROR, encode_plan_error(e)))?;
        if plan.outputs.len() != n_outputs {
            return Err((
                Status::ERROR,
                encode_plan_error(crate::PlanError::invalid(format!(
                    "internal error: the stage planned {} outputs, the host expects {n_outputs}",
                    plan.outputs.len()
                ))),
            ));
        }
        let exported = plan
            .outputs
            .iter()
            .map(|s| FFI_ArrowSchema::try_from(s.as_ref()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| bad_call(format!("output schema cannot be exported: {e}")))?;
        let info = serde_json::to_string(&PlanInfo::of(&plan)).expect("plain data serialises");
        // SAFETY: the host's callback table is valid for the call.
        let host = unsafe { &*host };
        // SAFETY: the callback copies the borrowed text.
        unsafe { (host.plan_info)(host.host, RawStr::new(&info)) };
        for (i, s) in exported.into_iter().enumerate() {
            // SAFETY: the host passes `n_outputs` slots; it owns the schemas from here on.
            unsafe { outputs.add(i).write(s) };
        }
        Ok(())
    })
}

unsafe extern "C" fn run_stage(
    stage: *const c_void,
    inputs: *mut FFI_ArrowArrayStream,
    n_inputs: usize,
    outputs: *mut FFI_ArrowArrayStream,
    n_outputs: usize,
    host: *const RunHost,
    out_error: *mut *mut PluginError,
) -> Status {
    guarded(out_error, || {
        // SAFETY: the host passes a live stage.
        let stage = unsafe { stage_ref(stage)? };
        if host.is_null()
            || (n_inputs > 0 && inputs.is_null())
            || (n_outputs > 0 && outputs.is_null())
        {
            return Err(bad_call("run: null pointer"));
        }
        // SAFETY: the host's context is valid for the call.
        let host = unsafe { &*host };
        // SAFETY: host text is valid for the call.
        let info: RunInfo = serde_json::from_str(unsafe { host_str(host.ctx_json, "ctx")? })
            .map_err(|e| bad_call(format!("run context is not valid JSON: {e}")))?;
        let mut tables: Vec<Table> = Vec::with_capacity(n_inputs);
        for i in 0..n_inputs {
            // SAFETY: the host passes `n_inputs` streams and gives them to the plugin: take each,
            // leaving a released one behind.
            let stream = unsafe { std::ptr::replace(inputs.add(i), FFI_ArrowArrayStream::empty()) };
            let table = import_table(stream)
                .map_err(|e| bad_call(format!("input {i} cannot be read: {e}")))?;
            tables.push(table);
        }
        let sinks = CtxSinks::default();
        let ctx = ExecCtx::new(
            &info.stage_id,
            info.batch_rows,
            info.demand,
            &info.protected,
            &sinks,
        );
        let result = stage.run_owned(tables, &ctx);
        // ABI v1 carries warnings only: a plugin's notes reach the report as warnings rather
        // than not at all.
        for w in sinks.warnings().into_iter().chain(sinks.notes()) {
            // SAFETY: the callback copies the borrowed text.
            unsafe { (host.warn)(host.host, RawStr::new(&w)) };
        }
        for (tmp, target) in sinks.staged() {
            let (tmp, target) = (tmp.to_string_lossy(), target.to_string_lossy());
            // SAFETY: the callback copies the borrowed text.
            unsafe { (host.stage_file)(host.host, RawStr::new(&tmp), RawStr::new(&target)) };
        }
        let out = result.map_err(|e| (Status::ERROR, encode_stage_error(e.to_string())))?;
        if out.len() != n_outputs {
            return Err((
                Status::ERROR,
                encode_stage_error(format!(
                    "internal error: the stage returned {} tables, the host expects {n_outputs}",
                    out.len()
                )),
            ));
        }
        for (i, t) in out.into_iter().enumerate() {
            // SAFETY: the host passes `n_outputs` released slots; it owns the streams from here.
            unsafe { outputs.add(i).write(export_table(&t)) };
        }
        Ok(())
    })
}

unsafe extern "C" fn destroy_stage(stage: *mut c_void) {
    if stage.is_null() {
        return;
    }
    // A panicking destructor must not unwind into the host; the stage is gone either way.
    let _ = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: `stage` came from `create_stage` and the host destroys it once.
        drop(unsafe { Box::from_raw(stage.cast::<Box<dyn Stage>>()) });
    }));
}

unsafe extern "C" fn free_error(error: *mut PluginError) {
    if error.is_null() {
        return;
    }
    // SAFETY: `error` and its text were allocated by `guarded` as a `Box<PluginError>` and a
    // `Box<str>`, and the host frees each error once.
    unsafe {
        let error = Box::from_raw(error);
        let text =
            std::ptr::slice_from_raw_parts_mut(error.message.ptr.cast_mut(), error.message.len);
        drop(Box::from_raw(text as *mut str));
    }
}

/// Exports stage factories from a `cdylib` as a sagnac plugin.
///
/// Each argument is an expression evaluating to a [`StageFactory`](crate::StageFactory), usually
/// a call like `my_stage::factory()` returning a [`TypedFactory`](crate::TypedFactory). Use it
/// once per library, at the crate root:
///
/// ```ignore
/// sagnac_engine::export_plugin!(despike::factory());
/// ```
///
/// It defines the two unmangled functions the host looks for (`sagnac_plugin_abi_version` and
/// `sagnac_plugin_register`); the factories are built on the first registration call.
#[macro_export]
macro_rules! export_plugin {
    ($($factory:expr),+ $(,)?) => {
        /// The sagnac plugin ABI version this library was built for.
        #[unsafe(no_mangle)]
        pub extern "C" fn sagnac_plugin_abi_version() -> u32 {
            $crate::plugin::abi::ABI_VERSION
        }

        /// The stages of this library (built on the first call, kept for the process).
        #[unsafe(no_mangle)]
        pub extern "C" fn sagnac_plugin_register(
            _host_abi_version: u32,
        ) -> *const $crate::plugin::abi::PluginDescriptor {
            static REGISTRATION: ::std::sync::OnceLock<$crate::plugin::sdk::Registration> =
                ::std::sync::OnceLock::new();
            fn factories() -> ::std::vec::Vec<::std::boxed::Box<dyn $crate::StageFactory>> {
                ::std::vec![$(::std::boxed::Box::new($factory) as ::std::boxed::Box<dyn $crate::StageFactory>),+]
            }
            $crate::plugin::sdk::register(
                &REGISTRATION,
                ::std::env!("CARGO_PKG_NAME"),
                ::std::env!("CARGO_PKG_VERSION"),
                factories,
            )
        }
    };
}
