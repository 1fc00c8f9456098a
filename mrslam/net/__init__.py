"""The one place that talks to the network: zenoh sessions, key expressions, the wire format, byte accounting."""
