//! The wire contract: a peer speaking another protocol version fails when it opens the
//! service, with an error that says so.

use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeSpecifier};
use tribo_protocol::{ActuatorSample, PROTOCOL_ATTRIBUTE, PROTOCOL_VERSION, ServiceNames};
use tribo_tests::*;

#[test]
fn a_peer_of_another_protocol_version_is_refused_at_open() {
    let instance = unique_instance("mismatch");
    let names = ServiceNames::new(&instance).unwrap();
    // Stand in for an old peer: create the actuator service claiming protocol version 0.
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let old = AttributeSpecifier::new()
        .define(
            &AttributeKey::new(PROTOCOL_ATTRIBUTE.as_bytes()).unwrap(),
            &"0".try_into().unwrap(),
        )
        .unwrap();
    let _service = node
        .service_builder(&names.actuator.as_str().try_into().unwrap())
        .publish_subscribe::<ActuatorSample>()
        .max_publishers(2)
        .max_subscribers(4)
        .subscriber_max_buffer_size(8)
        .history_size(0)
        .enable_safe_overflow(true)
        .create_with_attributes(&old)
        .unwrap();

    let dir = TempDir::new().unwrap();
    let cfg = write(
        dir.path(),
        "daemon.toml",
        &daemon_config(&instance, Toml::new()),
    );
    let out = run(dir.path(), "tribod", &tribod(), &[&cfg]);
    out.ended(ExitCode::Ipc);
    assert!(
        out.stderr.contains("protocol mismatch")
            && out.stderr.contains(&format!(
                "this build speaks tribo protocol {PROTOCOL_VERSION}, the peer that created the service speaks 0"
            )),
        "{}",
        out.stderr
    );
}
