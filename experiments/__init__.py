"""One module per result of the seed: retrieval, adaptation (dense and sparse), ablations,
continual learning, library size. Each is one command,

    python -m experiments.<name> --preset smoke|full [--out results/] [--cache DIR]

writing results/<name>.md (a table of mean and standard deviation over seeds), results/<name>.json
(the raw numbers) and a PNG. The experiments call the library's functions (srsa_jax.adapt,
srsa_jax.continual, srsa_jax.retrieval, srsa_jax.transfer), never the CLI; shared artefacts
(specialist library, transfer matrix, features) are built once per preset (experiments.common), at
the sizes of experiments.presets; experiments.reports writes the tables and plots.
"""
