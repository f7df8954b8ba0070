site_name: levjax
site_description: Robust learning from demonstrations of mixed, unlabelled quality, in JAX
docs_dir: docs
site_dir: out/site
strict: true
nav:
  - Home: index.md
  - Using levjax: guide.md
  - Results: results.md
  - Design notes: design.md
  - Leverage fidelity study: leverage-fidelity.md
  - Leverages vs ILEED and DWBC: comparison.md
  - Where leverages matter: studies.md
  - Where the network fails: diagnosis.md
  - Beyond the simulator: beyond.md
  - Performance: performance.md
  - Changelog (performance): changelog.md
  - Scaling past partitions: scaling.md
  - API reference:
      - levjax.kernels: api/kernels.md
      - levjax.linalg: api/linalg.md
      - levjax.gp: api/gp.md
      - levjax.approx: api/approx.md
      - levjax.leverage: api/leverage.md
      - levjax.selection: api/selection.md
      - levjax.preprocessing: api/preprocessing.md
      - levjax.nn: api/nn.md
      - levjax.baselines: api/baselines.md
      - levjax.sim: api/sim.md
      - levjax.data: api/data.md
      - levjax.evaluate: api/evaluate.md
      - levjax.expertise: api/expertise.md
      - levjax.policies: api/policies.md
      - levjax.recipes: api/recipes.md
      - levjax.gym: api/gym.md
      - levjax.variants: api/variants.md
      - levjax.experiment: api/experiment.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            # shapes and types are written in the prose of each argument (``(n, d)``),
            # and related arguments are documented together ("x, y, groups: ...")
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
