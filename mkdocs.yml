site_name: rlbmi
site_description: A workbench for reinforcement-learning brain-machine interfaces (Q-KTD, the paper's analysis, Rerun)
docs_dir: docs
strict: true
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
  - pymdownx.arithmatex:
      generic: true
extra_css:
  - stylesheets/extra.css
extra_javascript:
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js
hooks:
  - docs/hooks/generated.py
exclude_docs: |
  hooks/
  figures/*.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
nav:
  - Getting started: index.md
  - Commands:
      - Overview: commands/index.md
      - rlbmi run: commands/run.md
      - rlbmi replay: commands/replay.md
      - rlbmi compare: commands/compare.md
      - rlbmi report: commands/report.md
      - rlbmi study: commands/study.md
      - rlbmi live: commands/live.md
      - rlbmi stream: commands/stream.md
      - rlbmi recover: commands/recover.md
      - rlbmi scenarios: commands/scenarios.md
  - Notebooks: notebooks.md
  - File formats: formats.md
  - Outputs: outputs.md
  - Methods:
      - Q-KTD, the projection and the pre-images: methods.md
      - Planes that agree with the decoder: picture.md
      - Who failed, the user or the decoder: attribution.md
  - Reading the recording:
      - The views and their layers: views.md
      - The web viewer's latency: serve-latency.md
  - Studies on a Ray cluster: studies.md
  - Live with a rig over LSL: live.md
  - Python API: api.md
  - Threat model: threat-model.md
  - References: references.md
