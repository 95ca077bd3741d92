"""The link between body, brain and dashboard over zenoh (the only package importing zenoh).

:mod:`.keys` names every key expression, :mod:`.messages` encodes and decodes the versioned
binary messages (``docs/protocol.md``), :mod:`.link` opens sessions with secure defaults and
hands data over from zenoh's threads.
"""
