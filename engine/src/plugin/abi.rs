//! The C ABI between the `sagnac` host and a plugin library: only `#[repr(C)]` types, function
//! pointers and the Arrow C Data and Stream Interfaces cross it.
//!
//! A plugin exports two unmangled functions:
//! - [`ABI_VERSION_SYMBOL`]`() -> u32`, read before anything else; the host refuses a library
//!   whose version differs from [`ABI_VERSION`].
//! - [`REGISTER_SYMBOL`]`(host_abi_version: u32) -> *const PluginDescriptor`: a descriptor that
//!   lives as long as the process (libraries are never unloaded).
//!
//! Ownership: whoever allocates frees. Text and schemas the host passes in are borrowed for the
//! duration of one call. Input streams of `run` are moved to the plugin (it replaces them by
//! released ones); output schemas and streams are moved to the host, which frees them through
//! their Arrow release callbacks (plugin code). Errors are allocated by the plugin and freed by
//! the host through the stage's `free_error`. Stage instances are freed through `destroy`.
//!
//! Every function a plugin exports catches panics and reports [`Status::PANIC`]; the host's
//! callbacks never unwind either.

use std::ffi::c_void;

use arrow::ffi::FFI_ArrowSchema;
use arrow::ffi_stream::FFI_ArrowArrayStream;

/// The version of this ABI. Any change to a type or function in this module bumps it.
pub const ABI_VERSION: u32 = 1;

/// Name of the exported `extern "C" fn() -> u32` returning the plugin's ABI version.
pub const ABI_VERSION_SYMBOL: &str = "sagnac_plugin_abi_version";

/// Name of the exported `extern "C" fn(u32) -> *const PluginDescriptor`.
pub const REGISTER_SYMBOL: &str = "sagnac_plugin_register";

/// Signature of [`ABI_VERSION_SYMBOL`].
pub type AbiVersionFn = unsafe extern "C" fn() -> u32;

/// Signature of [`REGISTER_SYMBOL`].
pub type RegisterFn = unsafe extern "C" fn(host_abi_version: u32) -> *const PluginDescriptor;

/// Borrowed UTF-8 text: a pointer and a length in bytes, no terminating NUL. The receiver checks
/// that it is UTF-8.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct RawStr {
    pub ptr: *const u8,
    pub len: usize,
}

impl RawStr {
    /// Borrows a string for the duration of a call.
    pub fn new(s: &str) -> Self {
        Self {
            ptr: s.as_ptr(),
            len: s.len(),
        }
    }

    /// The empty text.
    pub const fn empty() -> Self {
        Self {
            ptr: std::ptr::null(),
            len: 0,
        }
    }

    /// The text, if it is valid UTF-8.
    ///
    /// # Safety
    /// `ptr` must point to `len` readable bytes that stay alive and unchanged for `'a` (or be
    /// null with `len == 0`).
    pub unsafe fn as_str<'a>(self) -> Result<&'a str, std::str::Utf8Error> {
        if self.ptr.is_null() || self.len == 0 {
            return Ok("");
        }
        // SAFETY: the caller guarantees `len` readable bytes at `ptr` for `'a`.
        let bytes = unsafe { std::slice::from_raw_parts(self.ptr, self.len) };
        std::str::from_utf8(bytes)
    }
}

/// The outcome of a plugin call. A transparent integer (not a Rust enum), so an unexpected value
/// from a foreign library is not undefined behaviour.
#[repr(transparent)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Status(pub i32);

impl Status {
    /// Success; every out-parameter is set.
    pub const OK: Status = Status(0);
    /// The stage reported an error (bad parameters, a plan error, bad data). The error text is
    /// JSON: `create` gives `[{"path", "message"}]`, `plan` gives `[{"param", "message"}]`,
    /// `run` gives `{"message"}`.
    pub const ERROR: Status = Status(1);
    /// The plugin panicked; the error text is the panic message (plain text).
    pub const PANIC: Status = Status(2);
    /// The host broke the calling contract (null pointer, wrong number of ports); plain text.
    pub const BAD_CALL: Status = Status(3);
}

/// An error allocated by the plugin; the host reads `message` and frees the whole error with the
/// stage's `free_error`.
#[repr(C)]
#[derive(Debug)]
pub struct PluginError {
    pub message: RawStr,
}

/// What a stage may know when it is created (mirrors [`crate::CreateCtx`]).
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct CreateCtxFfi {
    /// 1 when validating without input files.
    pub offline: u8,
    /// Directory of the pipeline file.
    pub pipeline_dir: RawStr,
}

/// Host callbacks during `plan`.
#[repr(C)]
#[derive(Debug)]
pub struct PlanHost {
    /// Opaque host state, passed back to the callbacks.
    pub host: *mut c_void,
    /// Called once on success with the plan's other parts as JSON:
    /// `{"needs": ["all" | {"columns": [..], "passthrough": bool}], "whole_series": bool,
    /// "warnings": [..]}`. The text is borrowed for the call.
    pub plan_info: unsafe extern "C" fn(host: *mut c_void, json: RawStr),
}

/// Host context and callbacks during `run`.
#[repr(C)]
#[derive(Debug)]
pub struct RunHost {
    /// Opaque host state, passed back to the callbacks.
    pub host: *mut c_void,
    /// The rest of [`crate::ExecCtx`] as JSON: `{"stage_id", "batch_rows", "demand": [null |
    /// [column, ..]] (per output port), "protected": [path, ..]}`.
    pub ctx_json: RawStr,
    /// Records a warning (already prefixed with the stage id) for the run report.
    pub warn: unsafe extern "C" fn(host: *mut c_void, text: RawStr),
    /// Records a file the stage staged: written to `tmp`, to be renamed to `target` when the
    /// whole run succeeds.
    pub stage_file: unsafe extern "C" fn(host: *mut c_void, tmp: RawStr, target: RawStr),
}

/// Creates a stage from its parameters (a TOML table as text). On success `*out_stage` is an
/// opaque stage freed with `destroy`.
pub type CreateFn = unsafe extern "C" fn(
    factory: *const c_void,
    params_toml: RawStr,
    ctx: *const CreateCtxFfi,
    out_stage: *mut *mut c_void,
    out_error: *mut *mut PluginError,
) -> Status;

/// Plans a stage. `inputs` are `n_inputs` schemas borrowed from the host; the plugin writes
/// `n_outputs` schemas into `outputs` (the host frees them through their release callbacks).
pub type PlanFn = unsafe extern "C" fn(
    stage: *const c_void,
    inputs: *const FFI_ArrowSchema,
    n_inputs: usize,
    outputs: *mut FFI_ArrowSchema,
    n_outputs: usize,
    host: *const PlanHost,
    out_error: *mut *mut PluginError,
) -> Status;

/// Runs a stage. Each input table is one Arrow C stream of record batches (moved to the
/// plugin); the plugin writes one stream per output port into `outputs` (moved to the host).
/// May be called concurrently on one stage for different files; must not start threads.
pub type RunFn = unsafe extern "C" fn(
    stage: *const c_void,
    inputs: *mut FFI_ArrowArrayStream,
    n_inputs: usize,
    outputs: *mut FFI_ArrowArrayStream,
    n_outputs: usize,
    host: *const RunHost,
    out_error: *mut *mut PluginError,
) -> Status;

/// Frees a stage made by `create`.
pub type DestroyFn = unsafe extern "C" fn(stage: *mut c_void);

/// Frees an error made by this plugin.
pub type FreeErrorFn = unsafe extern "C" fn(error: *mut PluginError);

/// One stage type of a plugin.
#[repr(C)]
#[derive(Debug)]
pub struct StageVTable {
    /// Opaque factory state, passed to `create`.
    pub factory: *const c_void,
    /// The stage type name, as pipelines write it in `type = "..."`.
    pub kind: RawStr,
    /// The stage's documentation, a JSON [`crate::StageDoc`].
    pub doc_json: RawStr,
    pub create: CreateFn,
    pub plan: PlanFn,
    pub run: RunFn,
    pub destroy: DestroyFn,
    pub free_error: FreeErrorFn,
}

/// What `sagnac_plugin_register` returns; valid for the life of the process.
#[repr(C)]
#[derive(Debug)]
pub struct PluginDescriptor {
    /// The plugin's [`ABI_VERSION`] (again, for a library that answers the first call wrongly).
    pub abi_version: u32,
    /// The plugin crate's name and version.
    pub name: RawStr,
    pub version: RawStr,
    /// Non-empty when registration failed (e.g. a stage factory panicked); then `n_stages = 0`.
    pub error: RawStr,
    pub stages: *const StageVTable,
    pub n_stages: usize,
}
