"""What the twin and the controllers share: the bus's key space and sessions, the messages and their
strict decoders, the scenario schema with its physical limits and the bundled scenarios, and
rate-limited logging. Both ``twin`` and ``controller_service`` depend on this package; it depends on
neither."""
