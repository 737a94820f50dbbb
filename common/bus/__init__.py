"""The bus layer: Zenoh sessions, the wire codec, message schemas, keys, process bootstrap."""
