"""What a hit does with light, composed by `jaxrt.integrator`: `lights` (the area-light kind table:
host packing, emitter geometry, device sampling), `materials` (the BRDF and the specular
children) and `textures` (colors at surface coordinates). Device code: nothing here imports scene
handling."""
