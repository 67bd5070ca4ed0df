site_name: cartpole-smc
site_description: The adaptive super-twisting sliding-mode cart-pole controller as FMUs, with co-simulation, studies and a HIL master
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
# docs_hooks.py generates the reference (CLI, FMU variables, CSV columns, changelog) at build.
hooks:
  - docs_hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            # numpydoc prose under "Parameters" that is not a parameter list (e.g. a table)
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
# Diataxis: one section per kind of page. A new page: add its file under the folder of its
# kind and one line here (a generated page: docs_hooks.PAGES too).
nav:
  - Home: index.md
  - Tutorials:
      - Your first study: tutorials/first-study.md
      - HIL from the sim rig to a card: tutorials/hil.md
  - How-to guides:
      - Install and get the FMUs: how-to/install.md
      - Use the FMUs in other tools: how-to/fmus-in-other-tools.md
      - The controller in FMI 3.0: how-to/fmi3-controller.md
      - Co-simulate from Python: how-to/cosimulate.md
      - Run robustness studies on Dask: how-to/studies.md
      - Run hardware in the loop: how-to/hil.md
      - Drive a DAQ card: how-to/daq-cards.md
      - Watch, stop and tune a run from a browser: how-to/live-view.md
  - Reference:
      - Command line: reference/cli.md
      - FMU variables: reference/fmu-variables.md
      - FMU behaviour: reference/fmus.md
      - FMI errors and the state machine: reference/fmi-errors.md
      - Exit statuses: reference/exit-status.md
      - CSV columns: data.md
      - UDP DAQ protocol: reference/protocol.md
      - Python API: reference/api.md
      - Layout: reference/layout.md
      - Changelog: changelog.md
  - Explanation:
      - Reading of the paper: reading.md
      - What the study finds: explanation/findings.md
      - LQR baseline and estimation: explanation/lqr-estimation.md
      - Chattering on the rig: chattering.md
      - FMU internals: explanation/fmu-internals.md
      - Safety bounds and timing: explanation/safety.md
      - Threat model of the DAQ link: explanation/threat-model.md
      - Where the project writes: explanation/output-paths.md
      - Rig presets and gains: explanation/rig-presets.md
      - Speed: explanation/speed.md
  - Results:
      - The paper's study: results/paper_study.md
      - The rig study: results/rig_study.md
      - The rig study on the real clock: results/rig_study_real.md
      - The limit cycle, one factor at a time: results/limit_cycle.md
      - Rig gains, tuned: results/rig_tune_gains.md
      - Swing-up gains, tuned: results/rig_tune_swingup.md
      - Swing-up pump, tuned: results/rig_tune_pump.md
      - Coulomb compensation, tuned: results/rig_tune_coulomb.md
      - Estimators on the encoders: results/estimation.md
      - Estimators in the closed loop: results/estimation_hil.md
      - Real-time figures: results/realtime.md
      - The live view's cost: results/live_view_cost.md
      - Sweep, robustness500: results/robustness500.md
      - Speed, the cost of a step: results/speed.md
      - Speed of the two plants: results/bench.md
