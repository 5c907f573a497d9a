"""Geometry: triangle meshes (`mesh`), scans as files give them (`scans`, `obj`), point-cloud
cleanup (`cloud`), the triangle rasteriser (`raster`), the UV atlas (`uv`), the head's frame
(`head_frame`)."""
