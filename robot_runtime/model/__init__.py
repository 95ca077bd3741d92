"""Robot model: immutable constants built once from a description, and pure functions on them."""
