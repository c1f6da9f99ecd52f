//! A refusal on the zenoh network: an error reply whose text is the reason and whose
//! encoding's schema is the kind (`text/plain;busy`). The bridge writes it, a client reads
//! it, both with these two functions.

use tribo_protocol::control::Refusal;
use zenoh::bytes::Encoding;

/// The encoding of a refusal of `kind`.
pub fn encoding(kind: Refusal) -> Encoding {
    Encoding::TEXT_PLAIN.with_schema(kind.name())
}

/// The kind a refusal's `encoding` carries; [`Refusal::Unknown`] from a bridge that sends
/// none, or one this build does not know.
pub fn kind(encoding: &Encoding) -> Refusal {
    encoding
        .to_string()
        .split_once(';')
        .map_or(Refusal::Unknown, |(_, schema)| Refusal::named(schema))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_survives_its_encoding_and_a_plain_reply_reads_as_unknown() {
        for k in Refusal::ALL {
            assert_eq!(kind(&encoding(k)), k);
        }
        assert_eq!(kind(&Encoding::TEXT_PLAIN), Refusal::Unknown);
    }
}
