//! The control service: `tribo/<instance>/control`, iceoryx2 request-response, through
//! which `triboctl` talks to a running `tribod`.
//!
//! Requests and responses are one fixed-size [`ControlMessage`] each, carrying UTF-8 JSON.
//! The server side is polled without blocking, so a slow or dead client can never stall
//! whoever polls it; the client waits with a timeout.

use core::time::Duration;

use iceoryx2::port::client::Client;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::server::ServerCreateError;

use crate::ipc::{OpenError, protocol_verifier, service_name};
use crate::{InvalidInstance, ServiceNames};

/// Bytes of text one message holds.
pub const BODY_BYTES: usize = 8184;

/// One request or response: a status and UTF-8 text (JSON).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("tribo::ControlMessage")]
pub struct ControlMessage {
    /// Length of the text in `body`.
    pub len: u32,
    /// 0 for a request or a successful response, 1 for an error response.
    pub status: u32,
    /// The text.
    pub body: [u8; BODY_BYTES],
}

/// Why a control exchange failed.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// The instance name is invalid.
    #[error(transparent)]
    InvalidInstance(#[from] InvalidInstance),
    /// The service could not be opened (no daemon, or another protocol version).
    #[error(transparent)]
    Open(#[from] OpenError),
    /// The text does not fit one message.
    #[error("the message is {0} bytes, more than the {BODY_BYTES} one message holds")]
    TooLong(usize),
    /// The text is not UTF-8.
    #[error("the message is not UTF-8")]
    NotUtf8,
    /// Sending or receiving failed.
    #[error("control transfer failed: {0}")]
    Transfer(String),
    /// No answer in time.
    #[error("no answer from tribod within {0:?}")]
    Timeout(Duration),
}

impl ControlMessage {
    /// A message holding `text`.
    pub fn new(status: u32, text: &str) -> Result<Self, ControlError> {
        if text.len() > BODY_BYTES {
            return Err(ControlError::TooLong(text.len()));
        }
        let mut body = [0u8; BODY_BYTES];
        body[..text.len()].copy_from_slice(text.as_bytes());
        Ok(Self {
            len: text.len() as u32,
            status,
            body,
        })
    }

    /// The text.
    pub fn text(&self) -> Result<&str, ControlError> {
        let len = (self.len as usize).min(BODY_BYTES);
        core::str::from_utf8(&self.body[..len]).map_err(|_| ControlError::NotUtf8)
    }
}

type Service = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    ControlMessage,
    (),
    ControlMessage,
    (),
>;

fn node(name: &str) -> Result<Node<ipc::Service>, OpenError> {
    set_log_level_from_env_or(LogLevel::Error);
    let err = |e: &dyn core::fmt::Debug| OpenError::Node {
        node: name.to_owned(),
        reason: format!("{e:?}"),
    };
    NodeBuilder::new()
        .config(&crate::cleanup::node_config())
        .name(&NodeName::new(name).map_err(|e| err(&e))?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| err(&e))
}

fn open(node: &Node<ipc::Service>, instance: &str, create: bool) -> Result<Service, ControlError> {
    let name = ServiceNames::new(instance)?.control;
    let builder = node
        .service_builder(&service_name(&name)?)
        .request_response::<ControlMessage, ControlMessage>()
        .max_clients(8)
        .max_servers(1);
    let result = if create {
        builder
            .open_or_create_with_attributes(&protocol_verifier())
            .map_err(|e| format!("{e:?}"))
    } else {
        builder
            .open_with_attributes(&protocol_verifier())
            .map_err(|e| format!("{e:?}"))
    };
    result.map_err(|reason| {
        ControlError::Open(OpenError::Service {
            service: name,
            reason,
        })
    })
}

/// The daemon's side.
pub struct ControlServer {
    server: Server<ipc::Service, ControlMessage, (), ControlMessage, ()>,
    _service: Service,
    _node: Node<ipc::Service>,
}

impl ControlServer {
    /// Opens (or creates) the control service of `instance` and its server port.
    pub fn open(instance: &str) -> Result<Self, ControlError> {
        let node = node("tribod-control")?;
        let service = open(&node, instance, true)?;
        let server = service.server_builder().create().map_err(|e| match e {
            // The start-up cleanup has removed what dead daemons held: this one lives.
            ServerCreateError::ExceedsMaxSupportedServers => ControlError::Transfer(format!(
                "another tribod serves instance {instance:?} (its control service has room for one)"
            )),
            e => ControlError::Transfer(format!("{e:?}")),
        })?;
        Ok(Self {
            server,
            _service: service,
            _node: node,
        })
    }

    /// Answers every pending request with `handle(text) -> Ok(answer) | Err(error)`.
    /// Never blocks. Returns how many requests were answered.
    pub fn poll(
        &self,
        mut handle: impl FnMut(&str) -> Result<String, String>,
    ) -> Result<usize, ControlError> {
        let mut answered = 0;
        while let Some(request) = self
            .server
            .receive()
            .map_err(|e| ControlError::Transfer(format!("{e:?}")))?
        {
            let reply = match request.payload().text() {
                Ok(text) => handle(text),
                Err(e) => Err(e.to_string()),
            };
            let message = match &reply {
                Ok(text) => ControlMessage::new(0, text),
                Err(text) => ControlMessage::new(1, text),
            }
            .or_else(|e| ControlMessage::new(1, &e.to_string()))?;
            // A client that went away meanwhile is no error of ours.
            let _ = request.send_copy(message);
            answered += 1;
        }
        Ok(answered)
    }
}

/// `triboctl`'s side.
pub struct ControlClient {
    client: Client<ipc::Service, ControlMessage, (), ControlMessage, ()>,
    _service: Service,
    _node: Node<ipc::Service>,
}

impl ControlClient {
    /// Connects to the control service of a running `tribod` on `instance`.
    pub fn connect(instance: &str) -> Result<Self, ControlError> {
        let node = node("triboctl")?;
        let service = open(&node, instance, false)?;
        let client = service
            .client_builder()
            .create()
            .map_err(|e| ControlError::Transfer(format!("{e:?}")))?;
        Ok(Self {
            client,
            _service: service,
            _node: node,
        })
    }

    /// Sends `text` and waits up to `timeout` for the answer: `Ok(answer)` or, when the
    /// daemon refused the request, `Err(Ok(reason))`.
    pub fn request(
        &self,
        text: &str,
        timeout: Duration,
    ) -> Result<Result<String, String>, ControlError> {
        let pending = self
            .client
            .send_copy(ControlMessage::new(0, text)?)
            .map_err(|e| ControlError::Transfer(format!("{e:?}")))?;
        let start = std::time::Instant::now();
        loop {
            if let Some(response) = pending
                .receive()
                .map_err(|e| ControlError::Transfer(format!("{e:?}")))?
            {
                let text = response.payload().text()?.to_owned();
                return Ok(if response.payload().status == 0 {
                    Ok(text)
                } else {
                    Err(text)
                });
            }
            if start.elapsed() > timeout {
                return Err(ControlError::Timeout(timeout));
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}
