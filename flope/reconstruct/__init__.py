"""Scene reconstruction: 3D Gaussian Splatting trained from posed images (:mod:`.train`)."""
