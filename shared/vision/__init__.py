"""The retina: rendering of the world (render), the Haar pyramid and foveal samples (wavelets),
cell labels from segmentation (labels), the weak generative models and their file format
(model), and their figures (figures).

No bus here (DESIGN.md section 5): gathering training frames from the physics and camera
cores is the composition root's job (aifpong.vision).
"""
