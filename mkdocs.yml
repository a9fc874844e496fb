site_name: dan_jax
site_description: Online learning of danger avoidance (DAN) for tendon-driven robots, in JAX, batched over MJX arms.
docs_dir: docs
strict: true
# With strict, these make a broken link, anchor or a page left out of the nav fail the build.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # The docstrings document several parameters in one line ("lower, upper: ...")
            # and give types in the signature only; griffe would flag both.
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]

nav:
  - Home: index.md
  - Concepts: concepts.md
  - Bring your own arm: byo_arm.md
  - Run it on your robot: robot.md
  - Experiments:
      - Danger prediction: experiments/danger_prediction.md
      - Online learning: experiments/online_learning.md
      - Muscle-length modification: experiments/modification.md
      - Prioritized IK: experiments/prioritized_ik.md
      - Sweep: experiments/sweep.md
      - Simulator calibration: experiments/calibration.md
  - Benchmarks: benchmarks.md
  - Reliability: reliability.md
  - Scaling: scaling.md
  - API reference:
      - dan_jax: api/dan_jax.md
      - sims: api/sims.md
