"""Multi-cloth alignment: one tracked mesh per garment plus the skin (paper section 5.3):
``clothcap track-garments``.

1. The segmented cloth template (:mod:`.template`): the body model's mesh cut with the first
   frame's vertex labels into the skin and one piece per garment, each with its own open
   boundary and named rings; a garment of another topology (a skirt) from a template of its
   own attached to the root joint (paper 6.1).
2. Stage 1 (:mod:`.aligner`), the multi-cloth template on the first frame (Eq. 15), over every
   part's vertices L, from the single-mesh alignment A_0 and at its pose theta_0:
   ``w_g E'_g + w_b E_bound + w_c E''_c + w_s E_lap + w_a E_smth`` with E'_g each part against
   the scan points segmented as its class (Eq. 16), E_bound each garment ring against the
   scan's hem points of that garment (Eq. 17, :mod:`.hems`), E''_c the edge coupling of every
   part to the posed body M(beta, theta) (Eq. 18), E_lap the Laplacian of each part's
   displacement (Eq. 19; on the skin as well as the garments) and E_smth the second
   differences along every ordered boundary loop (Eq. 20). The result is unposed (Eq. 8) into
   the multi-cloth template L_bar, posable with the body model.
3. Stage 2 tracks every frame: pose and translation from the previous frame with
   L = C(L_bar, theta), then L free with the coupling to C(L_bar, theta_k) (Eq. 21). The pose
   rounds also keep the spine's joints turning alike (``multi_cloth.w_spine_evenness``, not in
   the paper).
4. :mod:`.driver` runs the sequence, resumable, and keeps the template on disk.

The pose is not optimised together with free vertices (the paper optimises both in Eq. 15):
E''_c compares edge vectors and E_lap the Laplacian of the displacement, and a rotation of the
body changes neither much (the Laplacian of a rigid motion is zero), so with L free the pose
drifts and L_bar comes out turned against the body. Stage 1 keeps the single-mesh model fit's
theta_0; stage 2 finds theta_k with L = C(L_bar, theta) first, then frees L at that pose.
Hem points are matched both ways (each hem point to its nearest ring segment, each ring vertex
to its nearest hem point). The measurements behind these choices are in ``docs/decisions.md``.
"""
