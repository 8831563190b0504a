"""telepick detector service."""
