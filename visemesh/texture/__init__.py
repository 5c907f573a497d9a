"""Texture and colour: images (`images`), photos (`photos`), the colour chart (`chart`) and
the correction (`correction`), the camera model (`camera`), the atlas raster (`atlas`), what a
photo sees (`visibility`), baking (`bake`, `fill`) and the pooled upper teeth (`teeth`)."""
