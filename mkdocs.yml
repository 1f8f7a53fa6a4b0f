site_name: torchrl_frm
site_description: The Feature-Space Robustness Module (FRM) as TorchRL loss components
strict: true
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorial: tutorial.md
  - Library guide: library.md
  - Driving envs: driving.md
  - Recipes: recipes.md
  - Choosing an FRM setting: choosing.md
  - Results: results.md
  - Findings in brief: findings.md
  - Benchmarks: benchmarks.md
  - Testing: testing.md
  - API reference: api.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false   # the signatures carry the types
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
