"""telepick: 3D modelling, detection and click-to-pick for remote robot cells."""
