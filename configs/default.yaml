# Default settings of clothcap_torch. Every key is a field of clothcap_torch.config.Config;
# an unknown key is an error. Override from the command line with --set section.key=value.
runtime:
  device: cpu          # torch device of every tensor: cpu, cuda, cuda:1, ...
  dtype: float32       # float32 for runs (float64 only in gradient checks)
  threads: 1           # torch intra-op threads; 2 can be slower than 1 on a busy 2-core machine
  flush_denormal: true # denormal floats made LBS 10-30x slower on CPU
body:
  model: open          # "open" (shipped, licence-free) or the path of an SMPL .pkl/.npz
  num_betas: null      # use only the first N shape components (null: all)
synth:                 # clothcap synth: synthetic clothed 4D sequences with ground truth
  garments: tshirt_longpants  # a configuration in configs/garments/ (or a YAML path)
  frames: 30
  points: 150000       # scan points per frame
  seed: 0
  fps: 60.0
  units: mm            # units of the written scan files (ground truth is always metres)
  noise_sigma: 0.002   # depth noise along the view ray, metres
  outlier_fraction: 0.001
  skin_like_garment: null  # name of a garment coloured like the skin (hard segmentation)
demo:                  # clothcap demo: a synthetic sequence through every landed stage
  frames: 10
  points: 150000
  garments: tshirt_longpants
  seed: 0
