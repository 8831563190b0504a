"""telepick operator console: a web page over the bus (two 3D views, the paper's buttons)."""
