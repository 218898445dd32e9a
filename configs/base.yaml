# Shared defaults for every run; each config file below is merged over this one.
seed: 0
out_root: runs
data_dir: null          # null: $TORCHMORPH_DATA, else ../shared/data beside the repository
device: cpu             # of the correspondences and fits, e.g. cuda (scoring stays on the CPU)
jobs: 1                 # scans worked on at once, each in a worker process (CPU only; see torchmorph/config.py)
