"""telepick objectdb service."""
