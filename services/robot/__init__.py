"""telepick robot service."""
