"""telepick planner service."""
