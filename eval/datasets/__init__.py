"""Ground truth of the paper's datasets: Replica per-class meshes (3D), LERF-OVS and 3D-OVS masks (2D)."""
