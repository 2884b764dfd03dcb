"""CPU ray casting of scenes and the depth-sensor model."""
