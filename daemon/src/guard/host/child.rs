//! The host's side (`tribod --model-host FILE --probe-context CONTEXT`, the exchange's
//! memfd on descriptor 3, its [`Orders`] and the parameters on stdin).
//!
//! In order: map the exchange; read the orders and the parameters; close every other
//! descriptor; lock memory if asked; confine itself ([`tribo_rt::sandbox`]), naming each rule
//! granted or not on stdout; only then map the library and create the instance; say
//! `ready`, and answer calls until told to exit. It writes nothing to stdout after
//! `ready`, and opens nothing: after confinement it could not.

use std::io::{Read, Write};
use std::path::Path;

use tribo_plugin_api::ModelContext;
use tribo_plugin_api::host::{EstimateError, Instance, Library, StateTransferError};
use tribo_rt::ExitCode;

use tribo_rt::exchange::{Answer, Call, Mapping, Server};

use super::{Described, Op, Orders, input_of, status};

/// The descriptor the exchange arrives on.
pub const EXCHANGE_FD: i32 = 3;

fn say(words: std::fmt::Arguments<'_>) {
    let mut out = std::io::stdout().lock();
    let _ = out.write_fmt(words);
    let _ = out.write_all(b"\n");
    let _ = out.flush();
}

/// Runs the host; the exit code is for a host that could not start.
pub fn serve(file: &Path, context: &ModelContext) -> ExitCode {
    let map = match Mapping::map(EXCHANGE_FD) {
        Ok(map) => map,
        Err(e) => {
            say(format_args!(
                "refused cannot map the exchange on descriptor 3: {e}"
            ));
            return ExitCode::Failed;
        }
    };
    let mut text = String::new();
    if let Err(e) = std::io::stdin().read_to_string(&mut text) {
        say(format_args!("refused the orders are not UTF-8 text: {e}"));
        return ExitCode::Usage;
    }
    let (head, params) = text.split_once('\n').unwrap_or((&text, ""));
    let orders: Orders = match serde_json::from_str(head) {
        Ok(orders) => orders,
        Err(e) => {
            say(format_args!("refused the orders cannot be read: {e}"));
            return ExitCode::Usage;
        }
    };
    // Nothing the parent had open reaches the model: the exchange is mapped, stdin is
    // read; only stdout (the words above) and stderr stay.
    tribo_rt::sandbox::close_from(EXCHANGE_FD as u32);
    if orders.lock_memory {
        let rule = tribo_rt::sandbox::lock_memory();
        report(rule.name, rule.refused);
    }
    let reads = tribo_rt::sandbox::Reads {
        files: std::iter::once(file.to_owned())
            .chain(orders.reads.iter().cloned())
            .collect(),
    };
    for rule in tribo_rt::sandbox::confine(&reads) {
        report(rule.name, rule.refused);
    }
    let library = match Library::load(file) {
        Ok(library) => library,
        Err(e) => {
            say(format_args!("refused {e}"));
            return ExitCode::Plugin;
        }
    };
    let described = serde_json::to_string(&Described::of(&library)).expect("plain data");
    say(format_args!("described {described}"));
    let instance = if orders.create {
        match library.instantiate(params, context) {
            Ok(instance) => Some(instance),
            Err(e) => {
                say(format_args!("refused {e}"));
                return ExitCode::Plugin;
            }
        }
    } else {
        None
    };
    for warning in instance.iter().flat_map(|i| i.warnings()) {
        say(format_args!("warning {warning}"));
    }
    say(format_args!("ready"));
    answer_calls(Server::new(map), &library, instance);
    ExitCode::Ok
}

fn report(name: &str, refused: Option<String>) {
    match refused {
        None => say(format_args!("granted {name}")),
        Some(why) => say(format_args!("not-granted {name}: {why}")),
    }
}

/// Answers calls until [`Op::Exit`]. Allocates nothing per estimate.
fn answer_calls(mut server: Server, library: &Library, mut instance: Option<Instance>) {
    let mut weights = vec![0.0f64; (tribo_rt::exchange::DATA_BYTES - super::DIAGNOSTICS_AT) / 8];
    loop {
        let call = server.wait_call();
        let op = Op::of(call.op);
        if op == Some(Op::Exit) {
            drop(instance.take());
            server.answer(call.n, ok(0, 0));
            return;
        }
        let answer = match (&mut instance, op) {
            (_, Some(Op::Render)) => render(&mut server, library, call),
            (Some(instance), Some(op)) => {
                on_instance(&mut server, instance, call, op, &mut weights)
            }
            _ => Answer {
                status: status::UNKNOWN,
                value: 0,
                len: 0,
            },
        };
        server.answer(call.n, answer);
    }
}

fn ok(value: u64, len: u64) -> Answer {
    Answer {
        status: status::OK,
        value,
        len,
    }
}

fn estimate_answer(result: Result<f64, EstimateError>) -> Answer {
    let status = match result {
        Ok(_) => status::OK,
        Err(EstimateError::Panicked) => status::PANICKED,
        Err(EstimateError::NonFinite) => status::NON_FINITE,
        Err(_) => status::FAILED,
    };
    Answer {
        status,
        value: result.unwrap_or(f64::NAN).to_bits(),
        len: 0,
    }
}

fn transfer_answer(result: Result<usize, StateTransferError>) -> Answer {
    match result {
        Ok(len) => ok(0, len as u64),
        Err(StateTransferError::TooSmall { needed, .. }) => Answer {
            status: status::TOO_SMALL,
            value: 0,
            len: needed as u64,
        },
        Err(StateTransferError::Panicked) => Answer {
            status: status::PANICKED,
            value: 0,
            len: 0,
        },
        Err(StateTransferError::Refused) => Answer {
            status: status::REFUSED,
            value: 0,
            len: 0,
        },
    }
}

fn on_instance(
    server: &mut Server,
    instance: &mut Instance,
    call: Call,
    op: Op,
    weights: &mut [f64],
) -> Answer {
    let data = server.data();
    let len = (call.len as usize).min(data.len());
    match op {
        Op::Estimate => estimate_answer(instance.estimate(&input_of(&call.input))),
        Op::Reset => estimate_answer(instance.reset().map(|()| 0.0)),
        Op::Diagnostics => {
            let wanted = len.min(weights.len());
            let n = instance.diagnostics(&mut weights[..wanted]);
            let out = &mut data[super::DIAGNOSTICS_AT..];
            for (x, bytes) in weights[..n.min(wanted)].iter().zip(out.chunks_exact_mut(8)) {
                bytes.copy_from_slice(&x.to_le_bytes());
            }
            ok(n as u64, 0)
        }
        Op::Export => {
            let len = len.min(super::MAX_STATE_BYTES);
            transfer_answer(instance.export_state_into(&mut data[..len]))
        }
        Op::Import => {
            let len = len.min(super::MAX_STATE_BYTES);
            transfer_answer(instance.import_state_from(&data[..len]).map(|()| 0))
        }
        Op::LastError => {
            let text = instance.last_error();
            let n = text.len().min(data.len());
            data[..n].copy_from_slice(&text.as_bytes()[..n]);
            ok(0, n as u64)
        }
        Op::Render | Op::Exit => unreachable!("answered by the caller"),
    }
}

fn render(server: &mut Server, library: &Library, call: Call) -> Answer {
    let data = server.data();
    let len = (call.len as usize).min(data.len());
    let (status, text) = match library.render_state(&data[..len]) {
        Ok(text) if text.len() <= data.len() => (status::OK, text),
        Ok(text) => (
            status::REFUSED,
            format!(
                "the document is {} bytes, more than the {} a host exchange holds",
                text.len(),
                data.len()
            ),
        ),
        Err(e) => (status::REFUSED, e.to_string()),
    };
    let n = text.len().min(data.len());
    data[..n].copy_from_slice(&text.as_bytes()[..n]);
    Answer {
        status,
        value: 0,
        len: n as u64,
    }
}
