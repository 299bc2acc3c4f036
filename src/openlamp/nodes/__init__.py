"""The LAMP nodes: pure state machines that compose the rooms below them."""
