"""Scene composition (table and bin, physics-free settling) and camera placement."""
