"""Single-mesh alignment and sequence tracking (paper section 5.1, Eq. 3-10): ``clothcap align``.

Stage 1, the subject's cloth template from the A-pose frame (Eq. 3-8):

1. global alignment: the model in the A-pose of the prior, beta = 0, stood on the scan's floor
   and centred on it, turned to each of a few facings (the two directions perpendicular to the
   scan's widest horizontal axis, and the two along it); a short model-only fit per facing, the
   lowest data energy wins;
2. model-only fit (A = M, the coupling infinite): shape beta, pose theta and translation against
   the robust data term E_g, the pose prior E_theta and the shape prior E_beta, with the
   Geman-McClure bandwidth annealed;
3. free-form fit: A leaves the body to explain the cloth, held by the edge coupling E_c to
   M(beta, theta) whose weight decreases round by round (larger on hands, feet and head);
4. the cloth template A_bar = unpose(A) (Eq. 8), posable as C(A_bar, theta).

Stage 2 tracks every later frame (Eq. 9-10): pose and translation warm-started from the
previous frame with A = C(A_bar, theta), then A_k free with the coupling to C(A_bar, theta_k).

Correspondences (the nearest face of each scan point on the current surface) come from a BVH
query under no_grad at the start of every round; the distances stay differentiable through the
barycentric points on the mesh. Each round is one ``torch.optim.LBFGS`` run (strong Wolfe) and
records its per-term energies.

Modules: :mod:`.single_mesh` (the aligner, both stages), :mod:`.robust_pose` (any-pose starts,
the limb and root searches, the per-part judgement of a fit), :mod:`.correspondences` (the mesh
topology and the scan-to-model / model-to-scan matches), :mod:`.checks` (what every frame is
judged on before it is written) and :mod:`.driver` (the sequence, resumable).
"""
