//! The unsafe `extern "C"` shims that turn a [`FrictionModel`] into a [`PluginDescriptor`].
//!
//! Written once, here; [`export_friction_model!`](crate::export_friction_model) instantiates
//! them for a model type. Every shim catches unwinding: a panic never crosses the boundary.

use core::ffi::c_void;
use std::panic::{AssertUnwindSafe, catch_unwind};

use crate::FrictionModel;
use crate::abi::{
    ABI_VERSION, ModelContext, PluginDescriptor, StrRef, TickInput, TickOutput, model_flags, status,
};

/// The heap object behind an instance pointer.
struct Instance<T> {
    model: T,
    /// Set when the model panicked: its invariants may be broken, so it is never called again.
    poisoned: bool,
    last_error: String,
}

/// The descriptor for `T`. Used by the export macro to build a `static`.
pub const fn descriptor<T: FrictionModel>() -> PluginDescriptor {
    let mut flags = 0;
    if T::PASSIVE {
        flags |= model_flags::PASSIVE;
    }
    if T::ADAPTIVE {
        flags |= model_flags::ADAPTIVE;
    }
    if T::USES_GAINS {
        flags |= model_flags::USES_GAINS;
    }
    PluginDescriptor {
        abi_version: ABI_VERSION,
        descriptor_size: size_of::<PluginDescriptor>() as u32,
        context_size: size_of::<ModelContext>() as u32,
        input_size: size_of::<TickInput>() as u32,
        output_size: size_of::<TickOutput>() as u32,
        flags,
        name: StrRef::from_static(T::NAME),
        version: StrRef::from_static(T::VERSION),
        state_format: StrRef::from_static(T::STATE_FORMAT),
        create: Some(create::<T>),
        destroy: Some(destroy::<T>),
        estimate: Some(estimate::<T>),
        reset: Some(reset::<T>),
        export_state: Some(export_state::<T>),
        import_state: Some(import_state::<T>),
        last_error: Some(last_error::<T>),
        diagnostics: Some(diagnostics::<T>),
        render_state: if T::RENDERS_STATE {
            Some(render_state::<T>)
        } else {
            None
        },
    }
}

fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    let message = payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "non-string panic payload".to_owned());
    format!("model panicked: {message}")
}

/// Copies `text` into the host's buffer, truncated at a character boundary; returns the
/// full length.
///
/// # Safety
/// `buf` must be null or valid for `cap` bytes of writes.
unsafe fn write_text(text: &str, buf: *mut u8, cap: usize) -> usize {
    if !buf.is_null() {
        let mut n = text.len().min(cap);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        // SAFETY: `buf` is valid for `cap >= n` bytes (caller), and `text` for `n` bytes.
        unsafe { core::ptr::copy_nonoverlapping(text.as_ptr(), buf, n) };
    }
    text.len()
}

/// Runs `f` on the instance unless it is poisoned; a panic poisons it.
///
/// # Safety
/// `instance` must be null or a pointer returned by `create::<T>` and not yet destroyed.
unsafe fn with_instance<T: FrictionModel>(
    instance: *mut c_void,
    f: impl FnOnce(&mut T) -> Result<(), String>,
) -> i32 {
    if instance.is_null() {
        return status::INVALID_ARGUMENT;
    }
    // SAFETY: non-null and created by `create::<T>` (caller); the host never calls one
    // instance from two threads at once.
    let instance = unsafe { &mut *(instance as *mut Instance<T>) };
    if instance.poisoned {
        return status::PANICKED;
    }
    match catch_unwind(AssertUnwindSafe(|| f(&mut instance.model))) {
        Ok(Ok(())) => status::OK,
        Ok(Err(message)) => {
            instance.last_error = message;
            status::ERROR
        }
        Err(payload) => {
            instance.poisoned = true;
            instance.last_error = panic_text(payload.as_ref());
            status::PANICKED
        }
    }
}

unsafe extern "C" fn create<T: FrictionModel>(
    params: *const u8,
    params_len: usize,
    context: *const ModelContext,
    out_instance: *mut *mut c_void,
    err: *mut u8,
    err_cap: usize,
    err_len: *mut usize,
) -> i32 {
    let fail = |message: &str| {
        // SAFETY: `err` is null or valid for `err_cap` bytes (ABI contract).
        let len = unsafe { write_text(message, err, err_cap) };
        if !err_len.is_null() {
            // SAFETY: non-null `err_len` points to a writable usize (ABI contract).
            unsafe { *err_len = len };
        }
    };
    if context.is_null() || out_instance.is_null() || (params.is_null() && params_len > 0) {
        fail("create: null argument");
        return status::INVALID_ARGUMENT;
    }
    let params = if params_len == 0 {
        &[][..]
    } else {
        // SAFETY: non-null and valid for `params_len` bytes (ABI contract).
        unsafe { core::slice::from_raw_parts(params, params_len) }
    };
    let Ok(params) = core::str::from_utf8(params) else {
        fail("parameters are not UTF-8");
        return status::INVALID_ARGUMENT;
    };
    // SAFETY: non-null and points to a ModelContext of the size this build knows (checked
    // by the host against `context_size`).
    let context = unsafe { &*context };
    match catch_unwind(|| T::create(params, context)) {
        Ok(Ok(model)) => {
            let warnings =
                catch_unwind(AssertUnwindSafe(|| model.warnings().join("\n"))).unwrap_or_default();
            if warnings.is_empty() {
                if !err_len.is_null() {
                    // SAFETY: non-null `err_len` points to a writable usize (ABI contract).
                    unsafe { *err_len = 0 };
                }
            } else {
                fail(&warnings);
            }
            let boxed = Box::new(Instance {
                model,
                poisoned: false,
                last_error: String::new(),
            });
            // SAFETY: `out_instance` is non-null and writable (ABI contract).
            unsafe { *out_instance = Box::into_raw(boxed) as *mut c_void };
            status::OK
        }
        Ok(Err(message)) => {
            fail(&message);
            status::ERROR
        }
        Err(payload) => {
            fail(&panic_text(payload.as_ref()));
            status::PANICKED
        }
    }
}

unsafe extern "C" fn destroy<T: FrictionModel>(instance: *mut c_void) {
    if instance.is_null() {
        return;
    }
    // SAFETY: created by `create::<T>` via Box::into_raw and destroyed once (ABI contract).
    let boxed = unsafe { Box::from_raw(instance as *mut Instance<T>) };
    // A panicking Drop must not unwind into the host.
    let _ = catch_unwind(AssertUnwindSafe(move || drop(boxed)));
}

unsafe extern "C" fn estimate<T: FrictionModel>(
    instance: *mut c_void,
    input: *const TickInput,
    output: *mut TickOutput,
) -> i32 {
    if input.is_null() || output.is_null() {
        return status::INVALID_ARGUMENT;
    }
    // SAFETY: both non-null and valid for their types (ABI contract, sizes checked at load).
    let (input, output) = unsafe { (&*input, &mut *output) };
    // SAFETY: `instance` comes from `create::<T>` (ABI contract).
    unsafe {
        with_instance::<T>(instance, |model| {
            output.friction_n = model.estimate(input);
            output.flags = 0;
            Ok(())
        })
    }
}

unsafe extern "C" fn reset<T: FrictionModel>(instance: *mut c_void) -> i32 {
    // SAFETY: `instance` comes from `create::<T>` (ABI contract).
    unsafe {
        with_instance::<T>(instance, |model| {
            model.reset();
            Ok(())
        })
    }
}

unsafe extern "C" fn export_state<T: FrictionModel>(
    instance: *mut c_void,
    buf: *mut u8,
    cap: usize,
    len: *mut usize,
) -> i32 {
    if len.is_null() {
        return status::INVALID_ARGUMENT;
    }
    let mut too_small = false;
    let out = if buf.is_null() || cap == 0 {
        &mut [][..]
    } else {
        // SAFETY: `buf` is valid for `cap` bytes of writes (ABI contract).
        unsafe { core::slice::from_raw_parts_mut(buf, cap) }
    };
    let copy_out = |model: &mut T| {
        // Straight into the host's buffer: the model decides whether that allocates.
        let written = model.export_state_into(out).unwrap_or_else(|needed| {
            too_small = true;
            needed
        });
        // SAFETY: `len` is non-null (checked above) and writable (ABI contract).
        unsafe { *len = written };
        Ok(())
    };
    // SAFETY: `instance` comes from `create::<T>` (ABI contract).
    let rc = unsafe { with_instance::<T>(instance, copy_out) };
    if rc == status::OK && too_small {
        status::BUFFER_TOO_SMALL
    } else {
        rc
    }
}

unsafe extern "C" fn import_state<T: FrictionModel>(
    instance: *mut c_void,
    buf: *const u8,
    len: usize,
) -> i32 {
    if buf.is_null() && len > 0 {
        return status::INVALID_ARGUMENT;
    }
    let state = if len == 0 {
        &[][..]
    } else {
        // SAFETY: non-null and valid for `len` bytes (ABI contract).
        unsafe { core::slice::from_raw_parts(buf, len) }
    };
    // SAFETY: `instance` comes from `create::<T>` (ABI contract).
    unsafe { with_instance::<T>(instance, |model| model.import_state(state)) }
}

unsafe extern "C" fn last_error<T: FrictionModel>(
    instance: *mut c_void,
    buf: *mut u8,
    cap: usize,
) -> usize {
    if instance.is_null() {
        return 0;
    }
    // SAFETY: `instance` comes from `create::<T>` (ABI contract); only read here.
    let instance = unsafe { &*(instance as *const Instance<T>) };
    // SAFETY: `buf` is null or valid for `cap` bytes (ABI contract).
    unsafe { write_text(&instance.last_error, buf, cap) }
}

unsafe extern "C" fn diagnostics<T: FrictionModel>(
    instance: *mut c_void,
    out: *mut f64,
    cap: usize,
) -> usize {
    if instance.is_null() || (out.is_null() && cap > 0) {
        return 0;
    }
    // SAFETY: `instance` comes from `create::<T>` (ABI contract); only read here.
    let instance = unsafe { &*(instance as *const Instance<T>) };
    if instance.poisoned {
        return 0;
    }
    let out = if cap == 0 {
        &mut [][..]
    } else {
        // SAFETY: `out` is valid for `cap` f64 writes (ABI contract).
        unsafe { core::slice::from_raw_parts_mut(out, cap) }
    };
    catch_unwind(AssertUnwindSafe(|| instance.model.diagnostics(out))).unwrap_or(0)
}

unsafe extern "C" fn render_state<T: FrictionModel>(
    state: *const u8,
    state_len: usize,
    out: *mut u8,
    cap: usize,
    out_len: *mut usize,
) -> i32 {
    if out_len.is_null() || (state.is_null() && state_len > 0) || (out.is_null() && cap > 0) {
        return status::INVALID_ARGUMENT;
    }
    let state = if state_len == 0 {
        &[][..]
    } else {
        // SAFETY: non-null and valid for `state_len` bytes (ABI contract).
        unsafe { core::slice::from_raw_parts(state, state_len) }
    };
    let (rc, text) = match catch_unwind(|| T::render_state(state)) {
        Ok(Ok(text)) if text.len() > cap => {
            // SAFETY: `out_len` is non-null (checked above) and writable (ABI contract).
            unsafe { *out_len = text.len() };
            return status::BUFFER_TOO_SMALL;
        }
        Ok(Ok(text)) => (status::OK, text),
        Ok(Err(message)) => (status::ERROR, message),
        Err(payload) => (status::PANICKED, panic_text(payload.as_ref())),
    };
    // SAFETY: `out` is null with cap 0, or valid for `cap` bytes (ABI contract).
    let full = unsafe { write_text(&text, out, cap) };
    // SAFETY: as above.
    unsafe { *out_len = full.min(cap) };
    rc
}
