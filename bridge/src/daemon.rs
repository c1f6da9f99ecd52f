//! One tribod instance, asked over its control service: the bridge's requests, its looks
//! and the live view's `set` all go through it.

use std::time::Duration;

use tribo_protocol::control::{Refusal, Refused};
use tribo_rt::control::ControlClient;

/// The connection to an instance, made when first needed and again after a failure.
#[derive(Default)]
pub struct Daemon {
    client: Option<ControlClient>,
}

impl Daemon {
    /// Asks the instance: its answer, its refusal, or ([`Refusal::Unreachable`]) why
    /// there was no answer.
    pub fn ask(
        &mut self,
        instance: &str,
        text: &str,
        timeout: Duration,
    ) -> Result<String, Refused> {
        let unreachable = |why: String| Refused::new(Refusal::Unreachable, why);
        if self.client.is_none() {
            self.client = Some(ControlClient::connect(instance).map_err(|e| {
                unreachable(format!("no tribod answers on instance {instance:?}: {e}"))
            })?);
        }
        let client = self.client.as_ref().expect("connected above");
        client.request(text, timeout).unwrap_or_else(|e| {
            // A daemon that restarted has a new server port: connect again next time.
            self.client = None;
            Err(unreachable(format!("instance {instance:?}: {e}")))
        })
    }
}
