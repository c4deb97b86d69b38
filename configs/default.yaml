# Default settings of clothcap_torch. Every key is a field of clothcap_torch.config.Config;
# an unknown key is an error. Override from the command line with --set section.key=value.
runtime:
  device: cpu          # torch device of every tensor: cpu, cuda, cuda:1, ...
  dtype: float32       # float32 for runs (float64 only in gradient checks)
  threads: 1           # torch intra-op threads; 2 can be slower than 1 on a busy 2-core machine
  blas_threads: 1      # numpy's and scipy's BLAS threads: their spinning slowed torch's threads
  exr_threads: null    # OpenEXR's compression threads (null: every core this process may use)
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
  skin_like_garment: null  # a garment of one colour within ~5 RGB levels of the skin (hard case)
  skin_tone: null      # 0 (lightest) .. 5 (darkest); null: drawn per subject
  garment_colours: []  # "garment=colour", one solid colour: navy red white black grey green denim
                       # khaki beige yellow pink teal (e.g. [tshirt=black] on skin_tone 5)
  garment_patterns: []  # "garment=pattern": solid, stripes, print, or waves (a known smooth
                       # pattern of the rest-pose position: synth.generator.known_pattern)
  lighting: directional  # or flat: a scan point's colour is its albedo plus camera noise
  cuts: []             # cap_sleeves, three_quarter_sleeves, crop_top, long_shorts, leggings,
                       # long_skirt: garments cut otherwise than their configuration's prior
                       # assumes
  leave_out: []        # garments made but not worn: the same subject, motion and colours
                       # without them (e.g. [hair]: does the hair move the fitted head?)
  motion: capture      # capture, arm_raise, jumping_jack, walk_turn, squat, arms_cross
  speed: 1.0           # motion speed factor: hands move this many times farther a frame
  start: 0.0           # seconds of the motion (natural speed) before frame 0: mid-motion takes
  first_pose: a_pose   # a_pose, t_pose, arms_down, mid_step: the stance the motion moves about
align:                 # single-mesh alignment (paper 5.1); metres; energies are means
  max_points: 30000    # scan points the optimiser uses (random subset; all are evaluated)
  min_points: 1000     # a frame with fewer points fails (the first: the run stops)
  correspondence_radius: 0.08  # BVH search radius (m); farther points are ignored
  yaw_candidates: 4    # facings tried by the global alignment
  init_sigmas: [0.3, 0.1, 0.1, 0.05]  # model-only rounds per facing candidate (no shape)
  model_sigmas: [0.1, 0.05, 0.03, 0.01, 0.005]  # Geman-McClure bandwidths (m), annealed (a 0.3
                       # first, from the A-pose, pulled searched arms overhead back down)
  model_rounds: 15     # rounds per bandwidth; each round updates the correspondences
  model_iterations: 5  # LBFGS iterations per round (one optimiser over all rounds)
  model_round_tolerance: 0.003  # before the refit, a bandwidth ends when a round lowers the
                       # energy by less than this share (0: every round; the refit runs every
                       # round; docs/decisions.md)
  beta_scale: 10.0     # shape is optimised as beta / beta_scale (pose and shape step alike)
  w_pose_prior: 0.0002 # the A-pose Gaussian prior: 0.002 pulled arms overhead and squats back
                       # to the A-pose (first-frame MPJPE 38-179 mm -> 6-24 mm)
  w_shape_prior: 0.0005
  free_sigmas: [0.03, 0.01, 0.005, 0.005, 0.003, 0.003]  # free-form rounds: A leaves the
                                      # body to explain the cloth (a first 0.01 left a head
                                      # the clothed shape put 1-3 cm off: p95 12.4 -> 10.0 mm)
  free_couplings: [0.3, 0.1, 0.1, 0.05, 0.05, 0.05]  # coupling weight per round (E_c is a
                                      # dimensionless squared strain per edge); ten times
                                      # this held A off a skirt between the legs (the skirt's
                                      # points 28-31% unlabelled) and off a squat's hands
                                      # (docs/decisions.md)
  free_iterations: 25
  coupling_extremity_weight: 10.0     # coupling on hands, feet and head (paper 5.1)
  w_laplacian: 3.0                    # smoothness of the cloth displacement A - M: keeps
                                      # folds at the collar and hems from flipping triangles
  track_sigmas: [0.1, 0.03, 0.01, 0.005]  # stage 2 per frame: pose rounds; the first, wide,
                                      # brings back limbs that moved far (fast motion)
  track_pose_iterations: 20
  track_free_iterations: 20
  lbfgs_history: 20    # LBFGS curvature pairs every fit of the stage keeps
  track_coupling: 0.5
  any_pose: true                      # stage 1 searches the limbs' poses: no A-pose needed
  search_candidates: 2                # facings (best by two-way chamfer) whose limbs are searched
  predict_motion: true                # tracking also tries the constant-velocity pose
  wide_round_skip: 1.1                # the first (wide) pose round is left out when the best
                                      # start's two-way chamfer is at most this factor times
                                      # the previous frame's fit's: nothing moved far (slow
                                      # motion); 0 runs it every frame
  w_model_to_scan: 0.5                # reverse data term (vertices to nearest scan points)
  search_sigma: 0.05                  # bandwidth (m) of the limb search's two-way chamfer
  lost_far: 0.02                      # a region is lost when more than lost_far_share of its
  lost_far_share: 0.2                 # scan points are farther than lost_far (m) from the
                                      # posed template C(A_bar, theta) (0.1 flagged loose
                                      # sleeves on raised arms, fitted at MPJPE 5-8 mm) ...
  search_far_share: 0.1               # ... above this share a limb is searched again
                                      # (cheap insurance: it kept fast frames on track; the
                                      # head and trunk only when lost: hair and loose tops)
  lost_vertex_gap: 0.03               # ... or its vertices lie farther (median, m) from the scan
  lost_p95_margin: 0.003              # a frame whose aligned mesh's p95 scan-to-mesh distance
                                      # exceeds the first frame's by more (m) is lost (relative:
                                      # loose garments raise every frame's p95 alike)
  lost_max_joint_step: 0.25           # m per frame: a joint that jumped farther is lost (15 m/s
                                      # at 60 fps; a limb whose points vanished goes anywhere)
  search_same_pose: 0.002             # m: a search run for a p95 jump alone (no limb far)
                                      # that moved no joint farther kept the pose: the residual
                                      # is the cloth's slow change from the template, not a
                                      # turn (a 60-frame capture's drift was searched every
                                      # frame from 30 on, moving joints 0.4-1.8 mm; a 4x
                                      # walk-turn's 5.5-33 mm, a 4x squat's from 1.3) ...
  search_trust_frames: 8              # ... and the jump test is left out for the next 1, 2,
                                      # 4 ... frames after such searches in a row, at most this
                                      # many; a search that moves a joint farther or a lost
                                      # frame ends it (0: the jump test runs every frame)
  search_pose_passes: 3               # a searched frame's pose rounds are run again while a
                                      # pass lowers their data term by more than 1% (a fast
                                      # frame is not converged after one: 4x walk-turn frame
                                      # 29, p95 11.6 -> 7.9 mm)
  max_mean_residual: 0.02             # a fit with a larger mean scan-to-mesh distance fails
  max_body_residual: 0.06             # ... or a larger mean scan-to-body-model distance (the
                                      # free-form mesh can hide a body off the scan; generator:
                                      # 5-6 mm tight clothes, 15 mm a skirt)
  min_coverage: 0.5                   # ... or scan points within 3 cm of less of the mesh's
                                      # vertices (a frame of a few points fits them exactly;
                                      # generator: 0.97 skirt - 0.995)
segment:               # garment segmentation (paper 5.2); unary costs are per vertex
  assign_radius: 0.05  # scan points farther than this (m) from the alignment have no vertex;
  grow_spacings: 3.0   # they take the label of a labelled scan point within this many scan
                       # spacings (the median nearest-point distance), transitively: a skirt
                       # between the legs, beyond the single mesh (0: label -1)
  boundary_neighbours: 6  # a point chooses by colour among the labels of its k nearest vertices
  clusters_per_class: 4  # first frame: k-means clusters per class, labelled by prior votes
  gmm_components: 3    # Gaussians per class in the HSV cone
  gmm_samples: 4000    # colour samples per class and frame behind a GMM
  posterior_floor: 0.001  # per-point cost -log p(class | colour) is capped at -log(floor)
  prior_in_posterior: true  # p(class | colour, body part): where colours are alike (a beige
                            # shirt on light skin) the body part decides
  w_appearance: 1.0    # appearance unary (Eq. 12), normalised by the mean points per vertex
  prior_costs: [0.0, 1.0, 8.0]  # garment prior (Eq. 13): likely, agnostic, unlikely
  w_pairwise: 1.0      # Potts weight per mesh edge (Eq. 14)
  layered_labels: true  # after the MRF, a piece of an inner garment whose every neighbour is
                       # one garment worn over it (not hair), flush with it (not boundary_step
                       # beneath it: seen through its opening), takes that garment's label (a
                       # print on a coat's back learnt as the shirt; segmentation/layers.py)
  first_frame_rounds: 2  # refits of the first frame's GMMs from its own MRF labels
  history: 5           # previous frames whose labels update the GMMs (plus the first frame)
  drift_tolerance: 2.0   # an update that costs the first frame's samples more (nats) is refused
  min_class_fraction: 0.005  # a class with a smaller share of scan points is missing
  ring_min_vertices: 8   # shorter boundary loops are holes or islands, never named
  ring_band_hops: 3      # mesh neighbourhood of a loop whose body parts name it
  ring_min_share: 0.3    # a loop takes a ring's name only with this share in its parts
  min_confidence: 0.85   # mean colour posterior of the chosen labels; lower is flagged
  max_prior_violation: 0.01  # share of vertices whose label the prior calls unlikely; more is
                             # flagged (the configuration does not fit the subject)
  min_label_evidence: 0.5  # per garment, how much besides the prior tells it from skin, 0..1:
                           # the larger of colour's (1 - confusion / confusion_full) and the
                           # offset's (standoff / 2 offset_threshold); lower is flagged, and
                           # multi-cloth refuses to cut its template from such a frame
  # geometric evidence (issue 17): each scan point's offset from the inner body (the body
  # model refitted to lie on the skin, under the cloth; segmentation/geometry.py)
  w_geometry: 1.0      # weight of the offset costs where colour cannot tell skin from a garment
  confusion_full: 0.25  # colour confusion (0 apart .. 0.5 same) at which geometry weighs fully
  offset_threshold: 0.007  # m; skin lies within it of the inner body, cloth beyond
  offset_width: 0.0015   # m; the softness of that threshold
  tight_cloth_cost: 4.0  # the most a point on the body costs a garment (cloth can touch it)
  inner_sigma: 0.005   # m; Geman-McClure bandwidth of the inner body's fit
  inner_inside_weight: 10.0  # scan points inside the body push this much harder than outside
  inner_limb_end_weight: 10.0  # points on the hands' and feet's sure skin (no garment covers
                       # it) hold the body on both sides this hard: a hand keeps its arm on
                       # the scan (the head, whose shape the model follows least, is not one)
  inner_limb_end_size: true  # the inner body's fit gives each hand and foot a size of its own
                       # (an offset along its normals): a hand bigger than the shape space
                       # makes still lies on its points, and holds its arm
  inner_from_minimal_scan: true  # with a minimally clothed scan of the subject (the manifest's
                       # minimal_scan or --mcs-scan), the inner body is its MCS (fitted as
                       # undress does) posed: an arm bigger than the shape space is in it
                       # (measured, cap sleeves seed 5: 0.944 -> 0.993 of the points right)
  minimal_offset_threshold: 0.004  # m; offset_threshold from that body: it lies on the skin,
                       # where the model's fit lies a few mm inside (chosen on 14 hard cases of
                       # 4 x 30k, checked on 4 subjects made after; docs/decisions.md)
  minimal_max_residual: 0.005  # m; that MCS farther (mean) from its own scan flags the first
                       # frame: a failed fit, or a scan that is not one clean body (1.8-2.2 mm
                       # measured on the generator's; set a priori, several times a scanner's
                       # noise; a scan of another subject fits its own MCS: that is
                       # retarget.mcs_max_skeleton_gap's check)
  inner_pose_weight: 1.0   # per rad^2 of pose change from the stage-1 fit
  inner_shape_weight: 0.001  # per unit beta^2
  inner_rounds: 6      # correspondence updates of the inner body's fit (first frame only)
  inner_iterations: 20  # LBFGS iterations per round
  inner_points: 15000  # scan points the inner body's fit uses at most
  geometry_points: 50000  # scan points per frame whose offset is measured (a random subset)
  offset_reach: 0.1    # m; a farther point's offset reads as this far out (the query stops
                       # there; every offset cost and weight is flat beyond 2 cm)
  skin_level_smoothing: 0.025  # m; the first frame is labelled again with offsets from its skin
                       # level: a field through its skin-labelled points, smooth over this
                       # (a body off the model's shape space; 0: not fitted)
  skin_level_reach: 0.1  # m; the skin level fades to 0 over this away from seen skin
  w_boundary: 2.0      # extra Potts weight where the offset has no step and colour is confused
  boundary_step: 0.004  # m; an offset step across which the extra weight is gone
  w_time: 1.0          # cost per vertex of a label other than the previous frame's
multi_cloth:           # multi-cloth alignment (paper 5.3): the paper's weights, for scans in mm:
                       # the data term sums Geman-McClure costs over scan points, boundary,
                       # coupling, Laplacian and ring terms sum squared lengths in mm^2
  # -- the scan's points
  max_points: 30000    # scan points per frame the optimiser uses (data sum scaled to all)
  reference_points: 150000  # data and boundary sums are scaled to a scan of this many points,
                            # so the paper's weights balance alike on sparse and dense scans
                            # (0: the scan's own count)
  correspondence_radius: 0.05  # m; scan points farther from their part are ignored
  # -- weights of Eq. 15 / 21 (per mm^2 where a term is a squared length)
  w_data: 1000.0       # w_g
  w_boundary: 20.0     # w_b when tracking
  w_boundary_template: 200.0  # w_b on the template (A-pose) frame (the paper: 20, which left
                              # loose hems 7-20 mm off the scan's, measured)
  w_coupling: 1.5      # w_c
  extremity_weight: 50.0  # w_c and w_s factor on hands, feet and head (as the coupling of
                          # 5.1): their small triangles would follow the scan noise and flip
  w_laplacian: 200.0   # w_s when tracking
  w_laplacian_template: 200.0  # w_s on the template (A-pose) frame (the paper: 2000, which
                               # held the rings on the single mesh's bridge, measured)
  w_ring_smoothness: 20.0  # w_a
  single_mesh_start_tolerance: 1.08  # stage 2's pose rounds start from the frame's single-mesh
                       # pose unless its data term is this many times that of the warm start
                       # from the previous frame (the single mesh lost the body)
  w_flip: 100000.0     # barrier on triangles turning over against C(L_bar, theta) (not in the
                       # paper; energies/cloth.flip_barrier)
  # -- stage 1, the template frame
  template_sigmas: [0.01, 0.005, 0.003, 0.003, 0.003]  # stage 1 rounds: data bandwidths (m)
  template_boundary_radii: [0.05, 0.03, 0.02, 0.015, 0.015]  # hem points farther from their
                                      # ring are left out of E_bound (m)
  template_iterations: 30
  lbfgs_history: 50    # LBFGS curvature pairs every fit of the stage keeps (torch's default is
                       # 100, the other stages keep 20): with 50, 25 pose iterations end lower
                       # than 40 did with 20 (docs/decisions.md)
  # -- stage 2, tracking: pose rounds, then free rounds
  track_pose_sigmas: [0.03, 0.01, 0.005]  # stage 2 per frame: pose-only rounds
  track_pose_iterations: 25  # LBFGS iterations per pose round: the pose was not converged at
                             # 20, and the cloth drifts along its unconverged directions
                             # (measured, 30 frames, 20 pairs: tangential drift 20 -> 40
                             # iterations, shirt 2.33 -> 2.20 mm, jersey 2.92 -> 2.87, 80: 2.82;
                             # 50 pairs and 25 iterations against 20 and 40: drift 6.93 -> 6.72
                             # and 4.91 -> 4.78 mm, 0.73x the evaluations)
  track_velocity: 0.8  # the warm start adds this share of the last frame's pose change: a fast
                       # knee bend outran the pose rounds without it (measured, 150 frames:
                       # drift 33 mm at 0, 16 at 0.5, 9 at 0.8); on slow motion it carries the
                       # pose's poorly determined directions along a little (30 frames: 2.6 mm
                       # at 0.5, 2.8 at 0.8)
  w_spine_evenness: 1.0  # the pose rounds' cost of the spine joints turning against each other
                         # (energies/terms.chain_unevenness), per rad^2 against the mean data
                         # cost per point: the parts' data hardly see it, and the torso's cloth
                         # slides with it (jersey drift 2.87 -> 1.96 mm: docs/decisions.md)
  spine_joints: [spine1, spine2, spine3]   # parent first; the body model's names
  track_sigmas: [0.003, 0.003]      # then free rounds
  track_boundary_radii: [0.02, 0.015]
  track_iterations: 20
  # -- the scan's hems (E_bound, Eq. 17)
  boundary_both_ways: true # E_bound from each hem point to its ring, and from each ring vertex
                           # to its nearest hem point (within the round's radius): where the
                           # first frame's cut left a stretch of ring centimetres from the hem
                           # no hem point is nearest to that stretch, and one way it stays
  boundary_radius: 0.03    # m; neighbourhood of the scan's hem test
  boundary_neighbours: 32
  boundary_offset: 0.5     # a point whose neighbours' centroid is off by this share of their
                           # mean distance is on a cloth edge (a half disc: 0.64, inside: ~0.1)
  boundary_reach: 0.03     # m; skin or an inner garment must lie this close past the edge (an
                           # edge where an outer garment starts is an occlusion, not a hem)
  hem_confidence: 0.9      # ... and be sure of its label by colour: a patch of the garment
                           # mislabelled as the garment beneath makes an edge that is no hem
  hem_opening_cosine: 0.5  # a hem point's edge faces out of the garment through its nearest
                           # ring (cosine above this): inside a loose sleeve the cameras see
                           # the inner sheet, whose edge faces back in or sideways towards the
                           # arm. Measured, 150k points, 30 frames, worst visible ring of the
                           # four configurations: 0.0 -> 9.7 mm (jersey's left sleeve), 0.3 ->
                           # 8.8, 0.5 -> 7.5 (hem points > 15 mm from a true hem: 9% -> 2%)
  # -- which points each part's data term sees
  min_colour_agreement: 0.5  # points whose colour posterior (segmentation) of their own label
                             # is lower are relabelled: arm skin under a loose sleeve, labelled
                             # as the sleeve by its nearest vertex, would pull the sleeve in
  relabel_confidence: 0.9    # ... to the label their colour gives at least this posterior, or
                             # left out; unlabelled points too (a skirt's cloth, too far from
                             # the single mesh)
  # -- the cut template
  rebind_rounds: 2         # L_bar takes the skinning weights of the body surface beneath it
                           # (0: those of the body vertex each part vertex was cut from)
  min_island_faces: 30     # label islands of the template smaller than this are merged away
  garment_opening_rings: 2  # the template's garments are opened (eroded, then dilated) by
                            # this many rings of faces: tongues of a garment's label up to
                            # ~4 faces wide go (a loose sleeve's label run 14 cm down the arm
                            # left its ring 24 mm from the hem; opened: see the issue notes)
  # -- sanity
  max_mean_residual: 0.02  # a part with a larger mean scan-to-mesh distance fails the frame
  accept_labels_in_doubt: false  # true: cut the template even from a frame whose garment
                           # labels rest on the prior alone (segment.min_label_evidence)
retarget:              # undressing and retargeting (paper 5.4, Eq. 22-25); energies are means of
                       # squared lengths in mm^2 (Geman-McClure costs for scan points)
  mcs_frames: 6        # frames the minimally clothed shape (MCS) is estimated from, no scan given
  mcs_sigmas: [0.015, 0.01, 0.005, 0.005]  # the MCS, from a minimally clothed scan or the
                       # sequence: one round (correspondence update) per skin bandwidth (m)
  mcs_iterations: 30   # LBFGS iterations per round
  mcs_max_skeleton_gap: 0.025  # m; a minimally clothed scan's MCS whose rest joints lie
                       # farther (mean, centred) from the clothed frames' fit's flags the
                       # frame: the scan of another subject (the subject's own: at most 14.7
                       # mm over 30 generator takes, coats and shoes included; another
                       # subject's: median 28 mm; docs/decisions.md)
  undress_sigmas: [0.015, 0.01, 0.005, 0.005]  # per frame: one round (correspondence update)
                       # of the undressed shape N_bar_k per skin-term bandwidth (m), coarse to
                       # fine (measured: 3 rounds at 5 mm left hands and feet 4-8 mm off)
  undress_iterations: 30  # LBFGS iterations per round
  undress_history: 50  # LBFGS curvature pairs kept: D_dyna is 3V unknowns under a stiff
                       # Laplacian (measured: 30 iterations with 50 pairs end where 40 with
                       # 20 did, 0.74x the evaluations; docs/decisions.md)
  skin_points: 20000   # skin scan points per frame the optimiser uses
  w_skin: 100.0        # skin scan points on the body (tight to visible skin)
  w_skin_reverse: 20.0 # skin vertices on their nearest skin scan point, robust: the skin term
                       # alone pulls only where points are, and a foot grew 9 mm past the scan
                       # (measured: visible-skin error 2.7 -> 1.5 mm)
  w_outside: 10.0      # body outside the cloth (it must stay inside)
  w_tight: 0.05        # body inside the cloth, robust: pulls it out to where the cloth is tight
  tight_sigma: 0.01    # m; bandwidth of that pull (looser cloth hardly pulls)
  w_mcs: 0.02          # per frame: N_bar_k close to the MCS
  w_pose: 10.0         # per frame: the pose, refined with N_bar_k on the MCS's joints, held near
                       # the tracking's (sum of squared radians)
  w_knee_hinge: 100.0  # per frame: the knees' turn off their flexion axis (squared radians): under
                       # a long skirt the single mesh's knees bent 11 deg sideways to fill it
                       # (measured: covered V2V 13.3 -> 11.3 mm; docs/decisions.md)
  w_detail: 0.002      # MCS from the sequence: the detail D off the model's shape space
  w_laplacian: 20.0    # smoothness of D (and of D_dyna) in the rest pose
  w_shape_prior: 0.001 # betas of the MCS estimate
  cloth_radius: 0.06   # m; covered body vertices farther than this from the cloth are left free
  margin: 0.002        # m; clearance the interpenetration resolution keeps (body, garments)
  resolve_rounds: 3    # passes of the interpenetration resolution
  uv_resolution: 1024  # texels per side of a displacement map (a vertex whose texel another one
                       # took moves to the nearest free texel)
quality:               # flags of a run without ground truth (eval/quality.py): they warn, fail nothing
  max_far_share: 0.05  # share of a tracked frame's scan points 2 cm or more from C(A_bar, theta)
  max_p95_mm: 20.0     # p95 scan-to-mesh distance (mm) of the aligned mesh and of each garment's
  min_coverage: 0.9    # share of the aligned mesh's vertices with a scan point near them
  max_label_jump: 0.05 # change of a class's share of the scan points from one frame to the next
  max_grown_share: 0.05  # share of a garment's scan points beyond the aligned mesh (labelled
                       # through the scan: its rings on A_k are doubtful; a skirt 11-15%)
  max_outside_share: 0.05  # share of the undressed body that lies outside the garments
export:                # clothcap export: USD / glTF of a run (viz/export.py)
  texture_radius: 0.01 # m; a garment texel takes its colour from the scan points this near it
  texture_frames: 10   # frames, evenly spaced over the export, its textures are baked from
demo:                  # clothcap demo: a synthetic sequence through every stage
  frames: 12           # at 30 fps and twice natural speed: the capture motion's wrists rise
  points: 150000       # 41 cm from the A-pose (hands up to 64 mm a frame); at 60 fps and
  garments: tshirt_longpants  # natural speed 10 frames did not move
  seed: 0
  fps: 30.0
  speed: 2.0
