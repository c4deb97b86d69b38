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
align:                 # single-mesh alignment (paper 5.1); metres; energies are means
  max_points: 30000    # scan points the optimiser uses (random subset; all are evaluated)
  min_points: 1000     # a first frame with fewer points is an error
  correspondence_radius: 0.08  # BVH search radius (m); farther points are ignored
  yaw_candidates: 4    # facings tried by the global alignment
  init_sigmas: [0.3, 0.1, 0.1, 0.05]  # model-only rounds per facing candidate (no shape)
  model_sigmas: [0.3, 0.1, 0.03, 0.01]  # Geman-McClure bandwidths (m), annealed
  model_rounds: 15     # rounds per bandwidth; each round updates the correspondences
  model_iterations: 5  # LBFGS iterations per round (one optimiser over all rounds)
  beta_scale: 10.0     # shape is optimised as beta / beta_scale (pose and shape step alike)
  w_pose_prior: 0.002
  w_shape_prior: 0.0005
  free_sigmas: [0.01, 0.005, 0.005, 0.005, 0.003, 0.003]  # free-form rounds: A leaves the
                                      # body to explain the cloth
  free_couplings: [3.0, 1.0, 1.0, 0.5, 0.5, 0.5]  # coupling weight per round (E_c is a
                                      # dimensionless squared strain per edge)
  free_iterations: 25
  coupling_extremity_weight: 10.0     # coupling on hands, feet and head (paper 5.1)
  w_laplacian: 3.0                    # smoothness of the cloth displacement A - M: keeps
                                      # folds at the collar and hems from flipping triangles
  track_sigmas: [0.03, 0.01, 0.005]   # stage 2 per frame: pose rounds
  track_pose_iterations: 20
  track_free_iterations: 20
  track_coupling: 0.5
  max_mean_residual: 0.02             # a fit with a larger mean scan-to-mesh distance fails
demo:                  # clothcap demo: a synthetic sequence through every landed stage
  frames: 10
  points: 150000
  garments: tshirt_longpants
  seed: 0
