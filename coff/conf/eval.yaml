# `coff eval`: run a pipeline (the `register` config: model=..., its stages, checkpoint, device) over a
# dataset plugin and score it (coff.cli.evaluate). `coff eval -m key=a,b ...` runs one job per combination.
defaults:
  - register
  - dataset: ???
  - _self_

out: outputs/eval/${now:%Y-%m-%d_%H-%M-%S}   # results folder (resumable); with -m the sweep's folder, a job per subfolder
benchmark: null        # name of the outputs (default: the dataset's benchmark, plus the subset's label)
method: null           # label of the summary row (default: model name, CoFF selection, checkpoint name)
limit: null            # only the first N pairs (a quick look, written under the benchmark's own name)
quiet: false           # no per-pair progress lines
reuse: null            # RUN_DIR: score the selected pairs from that run's per-pair files instead of running them
row: null              # a table config's row (+table=NAME, coff/conf/table): the overrides listed under rows.<row>
rows: null
subsets: null          # NAME: {planar_min: 0.7}: after the run, also score these subsets of its pairs from its own results (row <benchmark>_NAME)

hydra:
  run:
    dir: ${out}
  sweep:
    dir: ${out}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    name: eval
    chdir: false
    config:
      override_dirname:
        exclude_keys: [out, checkpoint, dataset.root, dataset.metadata, dataset.subset.pairs, reuse, device, quiet]   # paths make poor folder names
