site_name: jaxvesicle
site_description: Fluid vesicles wrapping spherical nanoparticles, in JAX
repo_url: https://github.com/jaxvesicle/jaxvesicle
docs_dir: docs
strict: true
validation:
  links:
    anchors: warn
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
exclude_docs: |
  hooks.py
  gen_tables.py
hooks:
  - docs/hooks.py
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.arithmatex
plugins:
  - search
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false
      include_source: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            members_order: source
            show_root_heading: true
            show_signature_annotations: false
            filters: ["!^_"]
nav:
  - Home: index.md
  - User guide:
      - Command line: cli.md
      - Scene files: scene-files.md
      - Validation: validation.md
      - Differentiable equilibria: differentiable.md
      - Finite temperature: thermal.md
      - Numerics: numerics.md
      - Performance: performance.md
      - Lab notes: lab-notes.md
      - Changelog: changelog.md
  - Details:
      - The equilibrium engine: engine.md
      - Continuum reference: continuum.md
      - Equilibrium landscapes: landscapes_equilibrium.md
      - Paper discretisation landscapes: landscapes_paper_discretisation.md
      - Window equilibrium: window_equilibrium.md
  - Examples:
      - examples/index.md
      - Geometry: notebooks/01_geometry.ipynb
      - Landscape: notebooks/02_landscape.ipynb
      - Biconcave vesicle: notebooks/03_biconcave.ipynb
      - Differentiable equilibria: notebooks/04_differentiable.ipynb
      - Finite temperature: notebooks/05_thermal.ipynb
  - API reference:
      - jaxvesicle: api/jaxvesicle.md
      - mesh: api/mesh.md
      - geometry: api/geometry.md
      - host_geometry: api/host_geometry.md
      - energies: api/energies.md
      - forces: api/forces.md
      - dynamics: api/dynamics.md
      - integrators: api/integrators.md
      - engine: api/engine.md
      - flips: api/flips.md
      - driver: api/driver.md
      - equilibrium: api/equilibrium.md
      - umbrella: api/umbrella.md
      - landscape: api/landscape.md
      - sweep: api/sweep.md
      - thermal: api/thermal.md
      - scenes: api/scenes.md
      - shapes: api/shapes.md
      - remesh: api/remesh.md
      - io: api/io.md
      - runfolder: api/runfolder.md
      - paraview: api/paraview.md
      - sidecar: api/sidecar.md
      - cache: api/cache.md
      - movie: api/movie.md
      - plots: api/plots.md
      - checks: api/checks.md
      - config: api/config.md
