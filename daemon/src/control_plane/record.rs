//! `record start NAME` and `record stop`: the trace file, through the writer thread.

use std::path::PathBuf;
use std::sync::mpsc;
use std::time::Duration;

use tribo_protocol::control::RecordAnswer;

use super::{ControlError, Manager};
use crate::files::Place;
use crate::writer::Recording;

/// How long the writer thread may take to open or close a file.
const WRITER_ANSWER: Duration = Duration::from_secs(5);

impl Manager {
    /// `record start` (`Some`: a name in `[paths] traces`) or `record stop` (`None`).
    pub(super) fn record(&mut self, name: Option<PathBuf>) -> Result<RecordAnswer, ControlError> {
        match name {
            Some(given) => {
                let path = self
                    .dirs
                    .name(Place::Traces, &given)
                    .map_err(|e| format!("record start {e}"))?;
                let reply = self.ask_writer(|reply| Recording::Start {
                    path: path.clone(),
                    reply,
                })?;
                reply?;
                self.recording_path = Some(path.clone());
                Ok(RecordAnswer::Started {
                    recording: path.display().to_string(),
                })
            }
            None => {
                let (path, rows) = self.ask_writer(|reply| Recording::Stop { reply })??;
                self.recording_path = None;
                Ok(RecordAnswer::Stopped {
                    stopped: path.display().to_string(),
                    rows,
                })
            }
        }
    }

    /// Sends the writer thread a request built around its reply channel, and waits for the
    /// reply.
    fn ask_writer<T>(
        &self,
        request: impl FnOnce(mpsc::Sender<T>) -> Recording,
    ) -> Result<T, ControlError> {
        let (reply, answer) = mpsc::channel();
        self.recording
            .send(request(reply))
            .map_err(|_| ControlError::WriterGone)?;
        answer
            .recv_timeout(WRITER_ANSWER)
            .map_err(|_| ControlError::WriterGone)
    }
}
