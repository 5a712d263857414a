"""The retina: rendering of the world (render), the Haar pyramid and foveal samples (wavelets).

No bus here (DESIGN.md section 5); the weak generative models and their file format will
live beside these modules.
"""
