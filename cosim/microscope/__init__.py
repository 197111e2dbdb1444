"""The microscope model: optics (eqs. 4, 18, 19), scenes and the camera that renders them."""
