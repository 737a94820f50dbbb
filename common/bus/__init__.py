"""The bus layer: Zenoh sessions and inboxes, the wire codec, message schemas, keys, the weights
follower, shared-memory cleanup, the parent watch of `bher run`'s children. The process
bootstrap is `bher.common.process`, a layer above."""
