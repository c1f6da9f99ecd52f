//! The control service's ports: `tribo/<instance>/control`, iceoryx2 request-response,
//! through which `triboctl` talks to a running `tribod`.
//!
//! What travels is [`tribo_protocol::control`]'s. The server side is polled without
//! blocking, so a slow or dead client can never stall whoever polls it; the client waits
//! with a timeout.

use core::time::Duration;

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::client::Client;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::server::ServerCreateError;
use tribo_protocol::control::{
    ControlMessage, MessageError, Refusal, Refused, Request, Response, STATUS_OK,
};
use tribo_protocol::{InvalidInstance, ServiceNames};

use crate::ipc::{OpenError, node, protocol_verifier, service_name};

/// Why an exchange on the control service failed.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The instance name is invalid.
    #[error(transparent)]
    InvalidInstance(#[from] InvalidInstance),
    /// The service could not be opened (no daemon, or another protocol version).
    #[error(transparent)]
    Open(#[from] OpenError),
    /// Another daemon serves the instance.
    #[error("another tribod serves instance {0:?} (its control service has room for one)")]
    Taken(String),
    /// A message could not be built or read.
    #[error(transparent)]
    Message(#[from] MessageError),
    /// Sending or receiving failed.
    #[error("control transfer failed ({what}): {reason}")]
    Transfer {
        /// What was being done.
        what: &'static str,
        /// iceoryx2's reason.
        reason: String,
    },
    /// No answer in time.
    #[error("no answer from tribod within {0:?}")]
    Timeout(Duration),
    /// The answer is not what the request calls for (another tribo version?).
    #[error("tribod's answer to {command} is not one this build reads: {reason}")]
    Answer {
        /// The request's command.
        command: &'static str,
        /// What serde found.
        reason: String,
    },
}

fn transfer(what: &'static str) -> impl Fn(&dyn core::fmt::Debug) -> ServiceError {
    move |e| ServiceError::Transfer {
        what,
        reason: format!("{e:?}"),
    }
}

type Service = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    ControlMessage,
    (),
    ControlMessage,
    (),
>;

fn open(node: &Node<ipc::Service>, instance: &str, create: bool) -> Result<Service, ServiceError> {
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
        ServiceError::Open(OpenError::Service {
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
    pub fn open(instance: &str) -> Result<Self, ServiceError> {
        let node = node("tribod-control")?;
        let service = open(&node, instance, true)?;
        let server = service.server_builder().create().map_err(|e| match e {
            // The start-up cleanup has removed what dead daemons held: this one lives.
            ServerCreateError::ExceedsMaxSupportedServers => {
                ServiceError::Taken(instance.to_owned())
            }
            e => transfer("creating the server port")(&e),
        })?;
        Ok(Self {
            server,
            _service: service,
            _node: node,
        })
    }

    /// The next waiting request, if any. Never blocks. A request is answered through
    /// [`Incoming::answer`], now or later: holding it keeps its client waiting, nothing
    /// else.
    pub fn receive(&self) -> Result<Option<Incoming>, ServiceError> {
        let request = self
            .server
            .receive()
            .map_err(|e| transfer("receiving a request")(&e))?;
        Ok(request.map(|request| Incoming { request }))
    }
}

/// A request taken off the control service, to be answered once.
pub struct Incoming {
    request: ActiveRequest<ipc::Service, ControlMessage, (), ControlMessage, ()>,
}

impl Incoming {
    /// The request's text.
    pub fn text(&self) -> Result<&str, MessageError> {
        self.request.payload().text()
    }

    /// Sends the answer, or the refusal with its kind as the status. An answer too long
    /// for one message goes as a refusal that says so. A client that went away meanwhile
    /// is no error of ours.
    pub fn answer(self, reply: Result<String, Refused>) {
        let message = match &reply {
            Ok(text) => ControlMessage::new(STATUS_OK, text),
            Err(refused) => ControlMessage::new(refused.kind as u32, &refused.reason),
        }
        .or_else(|e| ControlMessage::new(Refusal::Invalid as u32, &e.to_string()));
        if let Ok(message) = message {
            let _ = self.request.send_copy(message);
        }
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
    pub fn connect(instance: &str) -> Result<Self, ServiceError> {
        let node = node("triboctl")?;
        let service = open(&node, instance, false)?;
        let client = service
            .client_builder()
            .create()
            .map_err(|e| transfer("creating the client port")(&e))?;
        Ok(Self {
            client,
            _service: service,
            _node: node,
        })
    }

    /// Sends `text` and waits up to `timeout` for the answer: `Ok(answer)` or, when the
    /// daemon refused the request, `Err(refused)` with its kind.
    pub fn request(
        &self,
        text: &str,
        timeout: Duration,
    ) -> Result<Result<String, Refused>, ServiceError> {
        let pending = self
            .client
            .send_copy(ControlMessage::new(STATUS_OK, text)?)
            .map_err(|e| transfer("sending the request")(&e))?;
        let start = std::time::Instant::now();
        loop {
            if let Some(response) = pending
                .receive()
                .map_err(|e| transfer("receiving the answer")(&e))?
            {
                let text = response.payload().text()?.to_owned();
                return Ok(match Refusal::of_status(response.payload().status) {
                    None => Ok(text),
                    Some(kind) => Err(Refused::new(kind, text)),
                });
            }
            if start.elapsed() > timeout {
                return Err(ServiceError::Timeout(timeout));
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// Sends `request` and waits up to `timeout`: `Ok(answer)`, read as the type the
    /// request calls for, or, when the daemon refused it, `Err(refused)`.
    pub fn call(
        &self,
        request: &Request,
        timeout: Duration,
    ) -> Result<Result<Response, Refused>, ServiceError> {
        let text = serde_json::to_string(request).expect("requests are plain data");
        Ok(match self.request(&text, timeout)? {
            Ok(answer) => {
                Ok(
                    Response::parse(request, &answer).map_err(|e| ServiceError::Answer {
                        command: request.name(),
                        reason: e.to_string(),
                    })?,
                )
            }
            Err(reason) => Err(reason),
        })
    }
}
