"""The STN core: model buffers, geometry, grid generator, visibility, sampler, the module, losses."""
