"""jaxvesicle: fluid vesicles wrapping spherical nanoparticles, in JAX."""
