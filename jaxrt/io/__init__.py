"""Host-side I/O: EXR and PNG images, meshes."""
