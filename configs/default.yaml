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
demo:
  frames: 8            # frames of the demo motion
