"""telepick capture service."""
