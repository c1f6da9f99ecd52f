//! The host side: loading a plugin library, checking it, and calling it safely.
//!
//! [`Library::load`] opens the file with `dlopen`, finds [`ENTRY_SYMBOL`], reads the ABI
//! version before anything else, then compares the struct sizes. A loaded library is never
//! unloaded (`dlclose` is unsound with Rust's thread-local destructors), so a
//! [`Library`] is a cheap `'static` handle. [`Instance`] owns one model instance and turns
//! every status code into a typed error; its per-tick call allocates nothing.
//!
//! A library may also be mapped only elsewhere, in model host processes ([`remote`]):
//! then [`Library::instantiate`] starts a host and its [`Instance`] forwards every call
//! there, through the same methods.

pub mod remote;

use core::ffi::c_void;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use sha2::{Digest, Sha256};

use crate::abi::{
    ABI_VERSION, ENTRY_SYMBOL, EntryFn, MAX_DESCRIPTOR_STRING, ModelContext, PluginDescriptor,
    StrRef, TickInput, TickOutput, expected_sizes, model_flags, status,
};

/// Why a plugin library was refused.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file does not exist or cannot be read.
    #[error("plugin {path}: cannot read the file: {reason}")]
    Unreadable {
        /// The path given.
        path: PathBuf,
        /// The OS's reason.
        reason: String,
    },
    /// The file exists but the dynamic loader refused it (not a shared library, wrong
    /// architecture, missing dependency).
    #[error("plugin {path}: not a loadable shared library: {reason}")]
    NotALibrary {
        /// The path given.
        path: PathBuf,
        /// The dynamic loader's reason.
        reason: String,
    },
    /// The library does not export the entry function.
    #[error(
        "plugin {path}: the library has no `{symbol}` entry symbol; is it a tribo plugin built with export_friction_model!?"
    )]
    MissingEntry {
        /// The path given.
        path: PathBuf,
        /// The symbol looked for.
        symbol: &'static str,
    },
    /// The entry function returned a null descriptor.
    #[error("plugin {path}: the entry function returned no descriptor")]
    NullDescriptor {
        /// The path given.
        path: PathBuf,
    },
    /// The plugin was built against another ABI version.
    #[error(
        "plugin {path}: ABI version {found}, but this tribod speaks ABI version {expected}; rebuild the plugin against this tribo-plugin-api"
    )]
    AbiMismatch {
        /// The path given.
        path: PathBuf,
        /// The plugin's version.
        found: u32,
        /// This build's [`ABI_VERSION`].
        expected: u32,
    },
    /// A struct crossing the boundary has another size in the plugin.
    #[error(
        "plugin {path}: {what} is {found} bytes in the plugin but {expected} bytes here; rebuild the plugin against this tribo-plugin-api"
    )]
    SizeMismatch {
        /// The path given.
        path: PathBuf,
        /// Which struct.
        what: &'static str,
        /// Its size in the plugin.
        found: u32,
        /// Its size here.
        expected: u32,
    },
    /// A function pointer of the descriptor is null.
    #[error("plugin {path}: the descriptor's {field} function is null")]
    NullFunction {
        /// The path given.
        path: PathBuf,
        /// Which function.
        field: &'static str,
    },
    /// A descriptor string is longer than the ABI allows.
    #[error(
        "plugin {path}: the descriptor's {field} claims {len} bytes, more than the {MAX_DESCRIPTOR_STRING} a descriptor string may have"
    )]
    StringTooLong {
        /// The path given.
        path: PathBuf,
        /// Which field.
        field: &'static str,
        /// The length claimed.
        len: usize,
    },
    /// A descriptor string is not UTF-8.
    #[error("plugin {path}: the descriptor's {field} is not UTF-8")]
    BadString {
        /// The path given.
        path: PathBuf,
        /// Which field.
        field: &'static str,
    },
    /// The file's SHA-256 is not the one pinned.
    #[error("plugin {path}: SHA-256 {found} is not the pinned {expected}; refused before loading")]
    HashMismatch {
        /// The path given.
        path: PathBuf,
        /// The file's hash.
        found: String,
        /// The pinned hash.
        expected: String,
    },
    /// The file's headers show it cannot be mapped safely (see [`crate::elf`]).
    #[error("plugin {path}: {defect}")]
    Elf {
        /// The path given.
        path: PathBuf,
        /// What is wrong.
        defect: crate::elf::ElfDefect,
    },
    /// The private copy for [`Library::load_staged`] could not be written.
    #[error("plugin {path}: cannot stage a private copy in {dir}: {reason}")]
    Staging {
        /// The path given.
        path: PathBuf,
        /// The staging directory.
        dir: PathBuf,
        /// The OS's reason.
        reason: String,
    },
}

/// Why an instance could not be created.
#[derive(Debug, thiserror::Error)]
pub enum CreateError {
    /// The model refused its parameters.
    #[error("model {model}: create failed: {message}")]
    Refused {
        /// Model name.
        model: String,
        /// The model's message.
        message: String,
    },
    /// The model panicked while being created.
    #[error("model {model}: panicked in create: {message}")]
    Panicked {
        /// Model name.
        model: String,
        /// The panic message.
        message: String,
    },
}

/// A per-tick failure. `Copy` and allocation-free so the real-time path can return it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EstimateError {
    /// The model panicked now or earlier; the instance is poisoned.
    #[error("the model panicked")]
    Panicked,
    /// The model reported an error (see [`Instance::last_error`]).
    #[error("the model reported an error")]
    Failed,
    /// The estimate was NaN or infinite.
    #[error("the model returned a non-finite estimate")]
    NonFinite,
    /// The model's host did not answer within its budget (an instance of a library
    /// mapped elsewhere: [`remote`]).
    #[error("the model's host did not answer within its budget")]
    Late,
    /// The model's host process has ended ([`remote`]); its end is logged by the host's
    /// owner.
    #[error("the model's host process has ended")]
    HostEnded,
}

/// A failure of [`Instance::export_state_into`] or [`Instance::import_state_from`]: `Copy`
/// and allocation-free, for a hand-over at a tick boundary. The model's message is in
/// [`Instance::last_error`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum StateTransferError {
    /// The state needs more room than the buffer has.
    #[error("the state needs {needed} bytes, the buffer holds {capacity}")]
    TooSmall {
        /// Bytes the state needs.
        needed: usize,
        /// Bytes the buffer holds.
        capacity: usize,
    },
    /// The model refused (see [`Instance::last_error`]).
    #[error("the model refused")]
    Refused,
    /// The model panicked; the instance is poisoned.
    #[error("the model panicked")]
    Panicked,
}

/// A failure exporting or importing state.
#[derive(Debug, thiserror::Error)]
#[error("model {model}: {operation} failed: {message}")]
pub struct StateError {
    /// Model name.
    pub model: String,
    /// `export_state` or `import_state`.
    pub operation: &'static str,
    /// The model's message.
    pub message: String,
}

/// What loading a library cost, stage by stage (zero for a library not staged).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoadCost {
    /// Reading the file, hashing it and writing the private copy, in one pass.
    pub copy_and_hash: std::time::Duration,
    /// `dlopen` of the copy (mapping it, its relocations and initialisers, and, under
    /// `mlockall`, locking its pages) and the descriptor's checks.
    pub map_and_check: std::time::Duration,
}

/// A loaded, checked plugin library.
#[derive(Debug, Clone)]
pub struct Library {
    code: Code,
    flags: u32,
    load_cost: LoadCost,
    path: PathBuf,
    loaded_from: PathBuf,
    sha256: String,
    name: String,
    version: String,
    state_format: String,
}

fn read_str(path: &Path, field: &'static str, s: StrRef) -> Result<String, LoadError> {
    if s.ptr.is_null() {
        return Ok(String::new());
    }
    // Bounded before the slice is formed: a length the library does not hold would make
    // even the UTF-8 check read past its mapping.
    if s.len > MAX_DESCRIPTOR_STRING {
        return Err(LoadError::StringTooLong {
            path: path.to_owned(),
            field,
            len: s.len,
        });
    }
    // SAFETY: the descriptor's strings are static data of the loaded (never unloaded)
    // library, `len` bytes long (at most MAX_DESCRIPTOR_STRING), per the ABI.
    let bytes = unsafe { core::slice::from_raw_parts(s.ptr, s.len) };
    core::str::from_utf8(bytes)
        .map(str::to_owned)
        .map_err(|_| LoadError::BadString {
            path: path.to_owned(),
            field,
        })
}

/// Where a library's code runs.
#[derive(Debug, Clone)]
enum Code {
    /// Mapped in this process.
    Here(Functions),
    /// Mapped only in model host processes, which this starts.
    Elsewhere(std::sync::Arc<dyn remote::Spawner>),
}

/// The descriptor's functions, each checked non-null at load.
#[derive(Debug, Clone, Copy)]
struct Functions {
    create: crate::abi::CreateFn,
    destroy: crate::abi::DestroyFn,
    estimate: crate::abi::EstimateFn,
    reset: crate::abi::ResetFn,
    export_state: crate::abi::ExportStateFn,
    import_state: crate::abi::ImportStateFn,
    last_error: crate::abi::LastErrorFn,
    diagnostics: crate::abi::DiagnosticsFn,
    /// Optional: null when the model's state has no document.
    render_state: Option<crate::abi::RenderStateFn>,
}

impl Functions {
    /// Every function of `d`, or the first that is null.
    fn of(path: &Path, d: &PluginDescriptor) -> Result<Self, LoadError> {
        fn get<F>(path: &Path, field: &'static str, f: Option<F>) -> Result<F, LoadError> {
            f.ok_or_else(|| LoadError::NullFunction {
                path: path.to_owned(),
                field,
            })
        }
        Ok(Self {
            create: get(path, "create", d.create)?,
            destroy: get(path, "destroy", d.destroy)?,
            estimate: get(path, "estimate", d.estimate)?,
            reset: get(path, "reset", d.reset)?,
            export_state: get(path, "export_state", d.export_state)?,
            import_state: get(path, "import_state", d.import_state)?,
            last_error: get(path, "last_error", d.last_error)?,
            diagnostics: get(path, "diagnostics", d.diagnostics)?,
            render_state: d.render_state,
        })
    }
}

/// The longest document [`Library::render_state`] takes, bytes.
pub const MAX_RENDERED_STATE: usize = 64 * 1024 * 1024;

/// Libraries this process has mapped; none is ever unmapped.
static MAPPED: AtomicUsize = AtomicUsize::new(0);
/// Distinguishes the staged copies of one process.
static STAGED: AtomicUsize = AtomicUsize::new(0);

/// How many plugin libraries this process has mapped (each staged copy counts: they are
/// distinct mappings, and none is ever unloaded).
pub fn mapped_libraries() -> usize {
    MAPPED.load(Ordering::Relaxed)
}

/// The steps of mapping a library, in order, for an observer of [`Library::load_observed`]
/// (the pre-flight child reports each before it starts, so that a death names its step).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoadStep {
    /// `dlopen`: the file is mapped and its constructors run.
    Map,
    /// The entry function is called.
    Entry,
    /// The descriptor is read and checked.
    Descriptor,
}

/// Reads the whole file at `path`, hashes it and checks its headers.
fn read_checked(path: &Path) -> Result<(Vec<u8>, String), LoadError> {
    let bytes = std::fs::read(path).map_err(|e| LoadError::Unreadable {
        path: path.to_owned(),
        reason: e.to_string(),
    })?;
    crate::elf::check(&bytes).map_err(|defect| LoadError::Elf {
        path: path.to_owned(),
        defect,
    })?;
    let sha256 = format!("{:x}", Sha256::digest(&bytes));
    Ok((bytes, sha256))
}

/// A private copy of a plugin file, hashed and its headers checked, not yet mapped: what
/// a pre-flight examines and then [`Staged::map`]s, so that the bytes checked are the
/// bytes loaded. The copy is unlinked when this is dropped (a mapping outlives its name).
#[derive(Debug)]
pub struct Staged {
    path: PathBuf,
    file: PathBuf,
    sha256: String,
    copy_and_hash: std::time::Duration,
}

impl Staged {
    /// Copies `path` into `stage_dir` under a name unique to this process and load, hashes
    /// the bytes as read, checks them against `pin` (hex, any case) and checks the ELF
    /// headers ([`crate::elf::check`]). Nothing of the file runs.
    pub fn copy(path: &Path, stage_dir: &Path, pin: Option<&str>) -> Result<Self, LoadError> {
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        let started = std::time::Instant::now();
        let bytes = std::fs::read(path).map_err(|e| LoadError::Unreadable {
            path: path.to_owned(),
            reason: e.to_string(),
        })?;
        let sha256 = format!("{:x}", Sha256::digest(&bytes));
        if let Some(expected) = pin
            && !expected.eq_ignore_ascii_case(&sha256)
        {
            return Err(LoadError::HashMismatch {
                path: path.to_owned(),
                found: sha256,
                expected: expected.to_owned(),
            });
        }
        crate::elf::check(&bytes).map_err(|defect| LoadError::Elf {
            path: path.to_owned(),
            defect,
        })?;
        let stem = path
            .file_name()
            .map_or("plugin.so".into(), |n| n.to_string_lossy().into_owned());
        let file = stage_dir.join(format!(
            "tribo-{}-{}-{stem}",
            std::process::id(),
            STAGED.fetch_add(1, Ordering::Relaxed)
        ));
        let staging = |e: std::io::Error| LoadError::Staging {
            path: path.to_owned(),
            dir: stage_dir.to_owned(),
            reason: e.to_string(),
        };
        let mut copy = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o500)
            .open(&file)
            .map_err(staging)?;
        // From here the copy exists: a failure unlinks it (drop).
        let mut staged = Self {
            path: path.to_owned(),
            file,
            sha256,
            copy_and_hash: std::time::Duration::ZERO,
        };
        // No fsync: the copy only has to outlive the dlopen, from the page cache.
        copy.write_all(&bytes).map_err(staging)?;
        staged.copy_and_hash = started.elapsed();
        Ok(staged)
    }

    /// The file the copy was made from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The private copy: what a pre-flight examines.
    pub fn file(&self) -> &Path {
        &self.file
    }

    /// SHA-256 of the copied bytes, hex.
    pub fn sha256(&self) -> &str {
        &self.sha256
    }

    /// Maps the copy into this process and checks it; the copy is unlinked after.
    pub fn map(self) -> Result<Library, LoadError> {
        let mapping = std::time::Instant::now();
        let mut library = Library::open(&self.path, &self.file, self.sha256.clone(), &mut |_| {})?;
        library.load_cost = LoadCost {
            copy_and_hash: self.copy_and_hash,
            map_and_check: mapping.elapsed(),
        };
        Ok(library)
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.file);
    }
}

impl Library {
    /// Loads and checks the plugin at `path`, mapping the file itself.
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        Self::load_observed(path, &mut |_| {})
    }

    /// [`Library::load`], telling `on_step` each step before it starts.
    pub fn load_observed(
        path: &Path,
        on_step: &mut dyn FnMut(LoadStep),
    ) -> Result<Self, LoadError> {
        let (_, sha256) = read_checked(path)?;
        Self::open(path, path, sha256, on_step)
    }

    /// Loads and checks the plugin at `path` from a private copy in `stage_dir`
    /// ([`Staged::copy`], then [`Staged::map`]).
    ///
    /// The process then maps a file nobody else can touch: the original may be replaced
    /// on disk while loaded (rewriting a mapped library in place crashes the process that
    /// maps it), and the same path can be loaded twice as two libraries with separate
    /// statics (`dlopen` of a path or inode already loaded would return the old one).
    /// [`Library::load_cost`] says what each stage took.
    ///
    /// With `pin`, the bytes must hash to it (hex, any case), checked before anything of
    /// the file runs.
    pub fn load_staged(
        path: &Path,
        stage_dir: &Path,
        pin: Option<&str>,
    ) -> Result<Self, LoadError> {
        Staged::copy(path, stage_dir, pin)?.map()
    }

    /// Maps `file` (the original `path` or its staged copy) and checks it.
    fn open(
        path: &Path,
        file: &Path,
        sha256: String,
        on_step: &mut dyn FnMut(LoadStep),
    ) -> Result<Self, LoadError> {
        on_step(LoadStep::Map);
        let _call = crate::calls::ModelCall::enter();
        // SAFETY: loading a library runs its initialisers. tribo plugins are Rust cdylibs
        // whose initialisers are the standard library's; only configured files are loaded.
        let lib = unsafe {
            libloading::os::unix::Library::open(
                Some(file),
                libloading::os::unix::RTLD_NOW | libloading::os::unix::RTLD_LOCAL,
            )
        }
        .map_err(|e| LoadError::NotALibrary {
            path: path.to_owned(),
            reason: e.to_string(),
        })?;
        MAPPED.fetch_add(1, Ordering::Relaxed);
        // Never unloaded: see the module docs.
        let lib: &'static libloading::os::unix::Library = Box::leak(Box::new(lib));

        // SAFETY: the symbol is looked up with the signature every tribo plugin exports
        // (`EntryFn`); a library exporting the name with another signature is not a plugin.
        let entry = unsafe { lib.get::<EntryFn>(ENTRY_SYMBOL.as_bytes()) }.map_err(|_| {
            LoadError::MissingEntry {
                path: path.to_owned(),
                symbol: ENTRY_SYMBOL,
            }
        })?;
        on_step(LoadStep::Entry);
        // SAFETY: calling the entry function has no preconditions (the file's headers say
        // the symbol is a function: `elf::check`).
        let descriptor = unsafe { entry() };
        on_step(LoadStep::Descriptor);
        let library = Self::check(path, file, sha256, descriptor)?;
        crate::calls::record(crate::calls::MappedCode {
            name: library.name.clone(),
            path: library.path.clone(),
            sha256: library.sha256.clone(),
            ranges: crate::calls::code_ranges_around(*entry as *const core::ffi::c_void),
        });
        Ok(library)
    }

    /// A plugin linked into this binary (tests and benchmarks of the host side), given its
    /// descriptor (`tribo_plugin_api::shim::descriptor::<Model>()` in a `static`). Checked
    /// like a loaded one; `label` stands for its path.
    pub fn in_process(
        descriptor: &'static PluginDescriptor,
        label: &str,
    ) -> Result<Self, LoadError> {
        let path = Path::new(label);
        Self::check(path, path, String::new(), descriptor)
    }

    fn check(
        path: &Path,
        file: &Path,
        sha256: String,
        descriptor: *const PluginDescriptor,
    ) -> Result<Self, LoadError> {
        if descriptor.is_null() {
            return Err(LoadError::NullDescriptor {
                path: path.to_owned(),
            });
        }
        // The version is the first field and read alone, before trusting any other field.
        // SAFETY: every ABI version starts its descriptor with a u32 version.
        let found = unsafe { *(descriptor as *const u32) };
        if found != ABI_VERSION {
            return Err(LoadError::AbiMismatch {
                path: path.to_owned(),
                found,
                expected: ABI_VERSION,
            });
        }
        // SAFETY: same ABI version, so the pointer is to a static PluginDescriptor of this
        // layout; sizes are checked next.
        let descriptor: &'static PluginDescriptor = unsafe { &*descriptor };
        let found_sizes = [
            descriptor.descriptor_size,
            descriptor.context_size,
            descriptor.input_size,
            descriptor.output_size,
        ];
        for ((what, expected), found) in expected_sizes().into_iter().zip(found_sizes) {
            if found != expected {
                return Err(LoadError::SizeMismatch {
                    path: path.to_owned(),
                    what,
                    found,
                    expected,
                });
            }
        }
        Ok(Self {
            code: Code::Here(Functions::of(path, descriptor)?),
            flags: descriptor.flags,
            load_cost: LoadCost::default(),
            path: path.to_owned(),
            loaded_from: file.to_owned(),
            sha256,
            name: read_str(path, "name", descriptor.name)?,
            version: read_str(path, "version", descriptor.version)?,
            state_format: read_str(path, "state_format", descriptor.state_format)?,
        })
    }

    /// The model's name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// The model's version.
    pub fn version(&self) -> &str {
        &self.version
    }
    /// The exported state's format.
    pub fn state_format(&self) -> &str {
        &self.state_format
    }
    /// The file it was loaded from (for a staged library: the original).
    pub fn path(&self) -> &Path {
        &self.path
    }
    /// The file actually mapped: [`Library::path`], or the staged copy (unlinked since).
    pub fn loaded_from(&self) -> &Path {
        &self.loaded_from
    }
    /// True when the model's law depends on the controller's gains and reference (it must
    /// be re-created with the new [`ModelContext`] when they change).
    pub fn uses_gains(&self) -> bool {
        self.flags & model_flags::USES_GAINS != 0
    }
    /// What loading it cost, stage by stage ([`Staged::copy`] and [`Staged::map`] measure
    /// it; zero for a library loaded in place).
    pub fn load_cost(&self) -> LoadCost {
        self.load_cost
    }
    /// SHA-256 of the file, hex.
    pub fn sha256(&self) -> &str {
        &self.sha256
    }
    /// True when the library can render a state as a document ([`Library::render_state`]).
    pub fn renders_state(&self) -> bool {
        match &self.code {
            Code::Here(fns) => fns.render_state.is_some(),
            Code::Elsewhere(_) => self.flags & remote::RENDERS_STATE != 0,
        }
    }

    /// True when this process maps the library's code; false for one mapped only in
    /// model hosts ([`Library::elsewhere`]).
    pub fn is_mapped_here(&self) -> bool {
        matches!(self.code, Code::Here(_))
    }

    /// A document of an exported state (for the neuro-fuzzy model, a rulebase file), from
    /// the library's `render_state`; off the real-time thread (it allocates).
    pub fn render_state(&self, state: &[u8]) -> Result<String, StateError> {
        let fail = |message: String| StateError {
            model: self.name.clone(),
            operation: "render_state",
            message,
        };
        let fns = match &self.code {
            Code::Here(fns) => fns,
            Code::Elsewhere(spawner) => return spawner.render_state(state).map_err(fail),
        };
        let render = fns.render_state.ok_or_else(|| {
            fail("the model's state has no document (render_state is null)".into())
        })?;
        let mut out = vec![0u8; 64 * 1024];
        loop {
            let mut len = 0usize;
            let _call = crate::calls::ModelCall::enter();
            // SAFETY: `state` and `out` are valid for their lengths, `len` is writable; the
            // function needs no instance (ABI contract).
            let rc = unsafe {
                render(
                    state.as_ptr(),
                    state.len(),
                    out.as_mut_ptr(),
                    out.len(),
                    &mut len,
                )
            };
            match rc {
                status::BUFFER_TOO_SMALL if len > out.len() && len <= MAX_RENDERED_STATE => {
                    out.resize(len, 0);
                }
                status::BUFFER_TOO_SMALL => {
                    return Err(fail(format!(
                        "the document would take {len} bytes (at most {MAX_RENDERED_STATE})"
                    )));
                }
                status::OK => {
                    out.truncate(len.min(out.len()));
                    return String::from_utf8(out)
                        .map_err(|_| fail("the document is not UTF-8".into()));
                }
                _ => {
                    out.truncate(len.min(out.len()));
                    return Err(fail(String::from_utf8_lossy(&out).into_owned()));
                }
            }
        }
    }

    /// True when the model declares itself passive (`F(v) v >= 0`).
    pub fn is_passive(&self) -> bool {
        self.flags & model_flags::PASSIVE != 0
    }

    /// Creates an instance from a TOML parameter table (as text).
    pub fn instantiate(
        &self,
        params_toml: &str,
        context: &ModelContext,
    ) -> Result<Instance, CreateError> {
        let fns = match &self.code {
            Code::Here(fns) => *fns,
            Code::Elsewhere(spawner) => {
                let (remote, warnings) = spawner.instantiate(params_toml, context)?;
                return Ok(Instance {
                    library: self.clone(),
                    backend: Backend::Elsewhere(remote),
                    poisoned: false,
                    warnings,
                });
            }
        };
        let mut handle: *mut c_void = core::ptr::null_mut();
        let mut err = vec![0u8; 4096];
        let mut err_len = 0usize;
        let _call = crate::calls::ModelCall::enter();
        // SAFETY: all pointers are valid for the lengths passed; the descriptor was checked.
        let rc = unsafe {
            (fns.create)(
                params_toml.as_ptr(),
                params_toml.len(),
                context,
                &mut handle,
                err.as_mut_ptr(),
                err.len(),
                &mut err_len,
            )
        };
        err.truncate(err_len.min(err.len()));
        let message = String::from_utf8_lossy(&err).into_owned();
        let model = self.name.clone();
        match rc {
            status::OK if !handle.is_null() => Ok(Instance {
                library: self.clone(),
                backend: Backend::Here { fns, handle },
                poisoned: false,
                warnings: message.lines().map(str::to_owned).collect(),
            }),
            status::PANICKED => Err(CreateError::Panicked { model, message }),
            status::OK => Err(CreateError::Refused {
                model,
                message: "create returned OK but no instance".to_owned(),
            }),
            _ => Err(CreateError::Refused { model, message }),
        }
    }
}

/// One live model instance. Destroyed on drop.
#[derive(Debug)]
pub struct Instance {
    library: Library,
    backend: Backend,
    poisoned: bool,
    warnings: Vec<String>,
}

/// Where an instance lives.
#[derive(Debug)]
enum Backend {
    /// In this process: the library's functions and the model's handle.
    Here { fns: Functions, handle: *mut c_void },
    /// In a model host process.
    Elsewhere(Box<dyn remote::Remote>),
}

// SAFETY: FrictionModel requires Send, so the instance may move between threads; it is
// used from one thread at a time (&mut self). A remote one is Send by its trait.
unsafe impl Send for Instance {}

impl Instance {
    /// The library this instance came from.
    pub fn library(&self) -> &Library {
        &self.library
    }

    /// Warnings the model gave when it was created.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// Copies the model's internal values (weights) into `out`; returns how many it has.
    /// Allocation-free.
    pub fn diagnostics(&self, out: &mut [f64]) -> usize {
        if self.poisoned {
            return 0;
        }
        let (fns, handle) = match &self.backend {
            Backend::Here { fns, handle } => (fns, *handle),
            Backend::Elsewhere(remote) => return remote.diagnostics(out),
        };
        let _call = crate::calls::ModelCall::enter();
        // SAFETY: the handle is live, `out` valid for its length.
        unsafe { (fns.diagnostics)(handle, out.as_mut_ptr(), out.len()) }
    }

    /// True after a panic: the instance is never called again.
    pub fn is_poisoned(&self) -> bool {
        self.poisoned
    }

    /// One tick. Allocation-free; a non-finite estimate is an error, never a value.
    pub fn estimate(&mut self, input: &TickInput) -> Result<f64, EstimateError> {
        if self.poisoned {
            return Err(EstimateError::Panicked);
        }
        let (fns, handle) = match &mut self.backend {
            Backend::Here { fns, handle } => (&*fns, *handle),
            Backend::Elsewhere(remote) => {
                let result = remote.estimate(input);
                self.poisoned |= result == Err(EstimateError::Panicked);
                return result;
            }
        };
        let mut output = TickOutput::default();
        let _call = crate::calls::ModelCall::enter();
        // SAFETY: the handle is live, input and output valid for their checked sizes.
        let rc = unsafe { (fns.estimate)(handle, input, &mut output) };
        match rc {
            status::OK if output.friction_n.is_finite() => Ok(output.friction_n),
            status::OK => Err(EstimateError::NonFinite),
            status::PANICKED => {
                self.poisoned = true;
                Err(EstimateError::Panicked)
            }
            _ => Err(EstimateError::Failed),
        }
    }

    /// Back to the state right after create.
    pub fn reset(&mut self) -> Result<(), EstimateError> {
        let (fns, handle) = match &mut self.backend {
            Backend::Here { fns, handle } => (&*fns, *handle),
            Backend::Elsewhere(remote) => {
                let result = remote.reset();
                self.poisoned |= result == Err(EstimateError::Panicked);
                return result;
            }
        };
        let _call = crate::calls::ModelCall::enter();
        // SAFETY: the handle is live.
        match unsafe { (fns.reset)(handle) } {
            status::OK => Ok(()),
            status::PANICKED => {
                self.poisoned = true;
                Err(EstimateError::Panicked)
            }
            _ => Err(EstimateError::Failed),
        }
    }

    /// The text of the instance's last error or panic.
    pub fn last_error(&self) -> String {
        let (fns, handle) = match &self.backend {
            Backend::Here { fns, handle } => (fns, *handle),
            Backend::Elsewhere(remote) => return remote.last_error(),
        };
        let mut buf = vec![0u8; 1024];
        let _call = crate::calls::ModelCall::enter();
        // SAFETY: the handle is live, `buf` valid for its length.
        let len = unsafe { (fns.last_error)(handle, buf.as_mut_ptr(), buf.len()) };
        if len > buf.len() {
            buf.resize(len, 0);
            // SAFETY: as above, with the larger buffer.
            unsafe { (fns.last_error)(handle, buf.as_mut_ptr(), buf.len()) };
        }
        buf.truncate(len);
        String::from_utf8_lossy(&buf).into_owned()
    }

    fn state_error(&self, operation: &'static str) -> StateError {
        StateError {
            model: self.library.name.clone(),
            operation,
            message: self.last_error(),
        }
    }

    /// The model's state as bytes in its [`Library::state_format`].
    pub fn export_state(&mut self) -> Result<Vec<u8>, StateError> {
        let mut buf = vec![0u8; 256];
        loop {
            match self.export_state_into(&mut buf) {
                Ok(len) => {
                    buf.truncate(len);
                    return Ok(buf);
                }
                Err(StateTransferError::TooSmall { needed, .. }) if needed > buf.len() => {
                    buf.resize(needed, 0);
                }
                Err(_) => return Err(self.state_error("export_state")),
            }
        }
    }

    /// Writes the model's state into `buf`, returns its length. The host side allocates
    /// nothing; whether the model does is up to the plugin (see `docs/hot-swap.md`).
    pub fn export_state_into(&mut self, buf: &mut [u8]) -> Result<usize, StateTransferError> {
        if self.poisoned {
            return Err(StateTransferError::Panicked);
        }
        let (fns, handle) = match &mut self.backend {
            Backend::Here { fns, handle } => (&*fns, *handle),
            Backend::Elsewhere(remote) => {
                let result = remote.export_state_into(buf);
                self.poisoned |= result == Err(StateTransferError::Panicked);
                return result;
            }
        };
        let mut len = 0usize;
        let _call = crate::calls::ModelCall::enter();
        // SAFETY: the handle is live, `buf` valid for its length.
        let rc = unsafe { (fns.export_state)(handle, buf.as_mut_ptr(), buf.len(), &mut len) };
        self.transfer_status(rc, len, buf.len())
    }

    /// Replaces the model's state with `state`; the host side allocates nothing.
    pub fn import_state_from(&mut self, state: &[u8]) -> Result<(), StateTransferError> {
        if self.poisoned {
            return Err(StateTransferError::Panicked);
        }
        let (fns, handle) = match &mut self.backend {
            Backend::Here { fns, handle } => (&*fns, *handle),
            Backend::Elsewhere(remote) => {
                let result = remote.import_state_from(state);
                self.poisoned |= result == Err(StateTransferError::Panicked);
                return result;
            }
        };
        let _call = crate::calls::ModelCall::enter();
        // SAFETY: the handle is live, `state` valid for its length.
        let rc = unsafe { (fns.import_state)(handle, state.as_ptr(), state.len()) };
        self.transfer_status(rc, 0, 0).map(|_| ())
    }

    fn transfer_status(
        &mut self,
        rc: i32,
        len: usize,
        capacity: usize,
    ) -> Result<usize, StateTransferError> {
        match rc {
            status::OK => Ok(len),
            status::BUFFER_TOO_SMALL => Err(StateTransferError::TooSmall {
                needed: len,
                capacity,
            }),
            status::PANICKED => {
                self.poisoned = true;
                Err(StateTransferError::Panicked)
            }
            _ => Err(StateTransferError::Refused),
        }
    }

    /// Replaces the model's state with bytes from [`Instance::export_state`].
    pub fn import_state(&mut self, state: &[u8]) -> Result<(), StateError> {
        self.import_state_from(state)
            .map_err(|_| self.state_error("import_state"))
    }
}

impl Drop for Instance {
    fn drop(&mut self) {
        // A remote instance ends with its host, when the box drops.
        if let Backend::Here { fns, handle } = &self.backend {
            let _call = crate::calls::ModelCall::enter();
            // SAFETY: the handle is live and destroyed exactly once, here.
            unsafe { (fns.destroy)(*handle) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{FrictionModel, shim};

    struct Zero;

    impl FrictionModel for Zero {
        const NAME: &'static str = "zero";
        const VERSION: &'static str = "1";
        const STATE_FORMAT: &'static str = "none/1";
        fn create(_params: &str, _context: &ModelContext) -> Result<Self, String> {
            Ok(Self)
        }
        fn estimate(&mut self, _input: &TickInput) -> f64 {
            0.0
        }
        fn reset(&mut self) {}
        fn export_state(&self) -> Vec<u8> {
            Vec::new()
        }
        fn import_state(&mut self, _state: &[u8]) -> Result<(), String> {
            Ok(())
        }
    }

    static WHOLE: PluginDescriptor = shim::descriptor::<Zero>();
    static NO_RESET: PluginDescriptor = PluginDescriptor {
        reset: None,
        ..shim::descriptor::<Zero>()
    };
    static NO_DIAGNOSTICS: PluginDescriptor = PluginDescriptor {
        diagnostics: None,
        ..shim::descriptor::<Zero>()
    };

    #[test]
    fn a_null_function_is_refused_at_load_by_name() {
        assert!(Library::in_process(&WHOLE, "zero.so").is_ok());
        for (descriptor, field) in [(&NO_RESET, "reset"), (&NO_DIAGNOSTICS, "diagnostics")] {
            let err = Library::in_process(descriptor, "zero.so").unwrap_err();
            assert!(
                matches!(err, LoadError::NullFunction { field: f, .. } if f == field),
                "{err}"
            );
            assert_eq!(
                err.to_string(),
                format!("plugin zero.so: the descriptor's {field} function is null")
            );
        }
    }

    #[test]
    fn descriptor_strings_are_bounded_before_they_are_read() {
        static NAME: [u8; 4] = *b"nfis";
        static NOT_UTF8: [u8; 2] = [0xff, 0xfe];
        let file = Path::new("lib.so");
        let at = |bytes: &'static [u8], len| StrRef {
            ptr: bytes.as_ptr(),
            len,
        };
        // A length of 2^40 behind four bytes: refused without reading them.
        let err = read_str(file, "name", at(&NAME, 1 << 40)).unwrap_err();
        assert!(
            matches!(err, LoadError::StringTooLong { len, .. } if len == 1 << 40),
            "{err}"
        );
        assert!(err.to_string().contains("name claims 1099511627776 bytes"));
        assert_eq!(read_str(file, "name", at(&NAME, 4)).unwrap(), "nfis");
        assert!(matches!(
            read_str(file, "version", at(&NOT_UTF8, 2)),
            Err(LoadError::BadString {
                field: "version",
                ..
            })
        ));
    }
}
