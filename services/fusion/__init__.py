"""telepick fusion service."""
