"""Pure NumPy geometry: the camera and pixel convention, poses and rotations, the view sphere, symmetries."""
