site_name: asap
site_description: >-
  Adaptive single-action policies: first- and second-order sequential action control
  with online estimation of linearly entering parameters, in JAX (float64).
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.suggest
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false
            members_order: source
            show_root_heading: true
            show_root_full_path: true
            show_root_members_full_path: false
            show_object_full_path: false
            show_category_heading: false
            show_if_no_docstring: false
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: false
            merge_init_into_class: true
            heading_level: 2
            filters: ["!^_"]

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Models: guide/models.md
      - Costs: guide/costs.md
      - Controllers: guide/controllers.md
      - Online estimation: guide/estimation.md
      - The adaptive loop: guide/adaptive.md
      - Simulation and results: guide/simulation.md
      - Actuators in the model: guide/actuators.md
      - Sweeps: guide/sweeps.md
      - Real time: guide/realtime.md
      - Gymnasium: guide/gymnasium.md
  - Theory:
      - The SAC cycle: theory/sac-cycle.md
      - Estimation: theory/estimation.md
  - Studies:
      - Cart-pendulum swing-up: studies/cart-pendulum.md
      - Gliding robotic fish: studies/glider.md
      - Tail-actuated robotic fish: studies/fish.md
      - Fish identification: studies/fish-identification.md
  - Benchmarks: benchmarks.md
  - Design:
      - Speed: design/speed.md
      - Measuring a cycle: design/measurement.md
      - The studies: design/studies.md
      - Sweeps: design/sweeps.md
      - The NMPC baseline: design/nmpc.md
      - Actuators in the model: design/actuators.md
      - Estimation that does not make tracking worse: design/estimation.md
  - Development: develop.md
  - API reference:
      - Core: api/core.md
      - Estimation: api/estimation.md
      - Simulation: api/simulation.md
      - Models: api/models.md
      - Studies: api/studies.md
      - Tools: api/tools.md
