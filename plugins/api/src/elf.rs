//! Static checks of a plugin file's bytes, before anything of it is mapped or run.
//!
//! `dlopen` trusts the file: a program header that points past the end of a truncated
//! copy is mapped anyway and the first touch of that page is a SIGBUS; an entry symbol
//! that is data is called anyway and the jump is a SIGSEGV. These checks read the ELF
//! headers with the `object` crate and refuse such a file with a reason.

use object::{Architecture, BinaryFormat, Object, ObjectKind, ObjectSegment, ObjectSymbol};

use crate::abi::ENTRY_SYMBOL;

/// What is wrong with a plugin file, found without running any of it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ElfDefect {
    /// The headers cannot be read (not ELF, or cut short inside them).
    #[error("not a loadable shared library: {0}")]
    Unparsable(String),
    /// An object of another format, architecture or kind.
    #[error("{found}, but this host loads {expected}")]
    WrongKind {
        /// What the file is.
        found: String,
        /// What this host maps.
        expected: String,
    },
    /// The ELF header places the program or section headers past the end of the file.
    #[error("its headers reach byte {claimed} but the file has {len}: the file is truncated")]
    HeadersPastEnd {
        /// One past the last header byte the ELF header claims.
        claimed: u64,
        /// The file's length.
        len: usize,
    },
    /// A loadable segment reaches past the end of the file: mapping it would fault.
    #[error(
        "loadable segment {index} spans bytes {start}..{end} but the file has {len}: the file is truncated"
    )]
    Truncated {
        /// Which `PT_LOAD` segment, from 0.
        index: usize,
        /// Its first byte in the file.
        start: u64,
        /// One past its last byte.
        end: u64,
        /// The file's length.
        len: usize,
    },
    /// The entry symbol is not exported at all.
    #[error(
        "the library has no `{ENTRY_SYMBOL}` entry symbol; is it a tribo plugin built with export_friction_model!?"
    )]
    NoEntry,
    /// The entry symbol is exported, but not as a defined function.
    #[error("the entry symbol `{ENTRY_SYMBOL}` is {0}, not a function")]
    EntryNotAFunction(String),
}

/// The architecture plugins are built for on this host.
fn host_architecture() -> Option<Architecture> {
    if cfg!(target_arch = "x86_64") {
        Some(Architecture::X86_64)
    } else if cfg!(target_arch = "aarch64") {
        Some(Architecture::Aarch64)
    } else {
        None
    }
}

/// Checks that `bytes` are a shared object for this host whose loadable segments all lie
/// inside the file and whose entry symbol is a defined function.
pub fn check(bytes: &[u8]) -> Result<(), ElfDefect> {
    if let Some(claimed) = headers_end(bytes)
        && claimed > bytes.len() as u64
    {
        return Err(ElfDefect::HeadersPastEnd {
            claimed,
            len: bytes.len(),
        });
    }
    let file = object::File::parse(bytes).map_err(|e| ElfDefect::Unparsable(e.to_string()))?;
    let arch = file.architecture();
    let kind = file.kind();
    let host = host_architecture();
    if file.format() != BinaryFormat::Elf
        || kind != ObjectKind::Dynamic
        || host.is_some_and(|h| h != arch)
    {
        return Err(ElfDefect::WrongKind {
            found: format!("a {:?} {kind:?} object for {arch:?}", file.format()),
            expected: format!(
                "ELF shared objects for {}",
                host.map_or("this architecture".into(), |h| format!("{h:?}"))
            ),
        });
    }
    for (index, segment) in file.segments().enumerate() {
        let (start, size) = segment.file_range();
        let end = start.saturating_add(size);
        if end > bytes.len() as u64 {
            return Err(ElfDefect::Truncated {
                index,
                start,
                end,
                len: bytes.len(),
            });
        }
    }
    let entry = file
        .dynamic_symbols()
        .find(|s| s.name_bytes() == Ok(ENTRY_SYMBOL.as_bytes()))
        .ok_or(ElfDefect::NoEntry)?;
    match entry.kind() {
        object::SymbolKind::Text if entry.is_definition() => Ok(()),
        object::SymbolKind::Data => Err(ElfDefect::EntryNotAFunction("a data object".into())),
        _ if !entry.is_definition() => Err(ElfDefect::EntryNotAFunction("undefined".into())),
        other => Err(ElfDefect::EntryNotAFunction(format!("of kind {other:?}"))),
    }
}

/// Where a 64-bit little-endian ELF file's program and section header tables end, by
/// its ELF header alone (`None` for anything else: the parser then says what it is).
fn headers_end(bytes: &[u8]) -> Option<u64> {
    let header = bytes.get(..64)?;
    if &header[..4] != b"\x7fELF" || header[4] != 2 || header[5] != 1 {
        return None;
    }
    let u64_at = |at: usize| u64::from_le_bytes(header[at..at + 8].try_into().unwrap());
    let u16_at = |at: usize| u64::from(u16::from_le_bytes([header[at], header[at + 1]]));
    let table_end = |offset: u64, size: u64, count: u64| offset.saturating_add(size * count);
    let program = table_end(u64_at(0x20), u16_at(0x36), u16_at(0x38));
    let sections = table_end(u64_at(0x28), u16_at(0x3a), u16_at(0x3c));
    Some(program.max(sections))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn garbage_and_empty_files_are_unparsable() {
        assert!(matches!(check(b""), Err(ElfDefect::Unparsable(_))));
        assert!(matches!(
            check(b"#!/bin/sh\necho not a library\n"),
            Err(ElfDefect::Unparsable(_))
        ));
    }

    #[test]
    fn a_cut_copy_is_called_truncated() {
        let me = std::fs::read(std::env::current_exe().unwrap()).unwrap();
        let err = check(&me[..4096]).unwrap_err();
        assert!(
            matches!(err, ElfDefect::HeadersPastEnd { len: 4096, .. }),
            "{err}"
        );
        assert!(err.to_string().ends_with("the file is truncated"));
    }

    #[test]
    fn a_program_is_not_a_shared_object() {
        // The test binary itself: an executable (ET_EXEC or a PIE, which object reports
        // as Executable), not a library.
        let me = std::fs::read(std::env::current_exe().unwrap()).unwrap();
        match check(&me) {
            Err(ElfDefect::WrongKind { .. } | ElfDefect::NoEntry) => {}
            other => panic!("{other:?}"),
        }
    }
}
