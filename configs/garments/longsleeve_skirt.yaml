# Garment configuration longsleeve_skirt: a skirt (to the knees or, cut long, to mid-calf) and a
# long-sleeved top, innermost layer first. Labels: 0 is skin, then the garments in this order.
# The class names are 4D-DRESS's (skin, hair, shoe, upper, lower, outer), so that a 4D-DRESS
# take's label files are compared by name. Schema: data_schema/garments.schema.json
#
# prior (paper 5.2, Eq. 13, Fig. 4): per semantic body part (clothcap_torch/body/parts.py),
# how plausible the class is there: likely, agnostic or unlikely. Parts a class does not list
# are unlikely for it. The costs of the three levels are segment.prior_* in configs/default.yaml.
# rings: the boundary loops of the garment and the body parts each one crosses; a found loop
# is named after the ring whose parts hold most of it.
name: longsleeve_skirt
skin:
  prior:
    likely: [head, hand_l, hand_r, foot_l, foot_r]
    agnostic: [neck, torso, hips, upper_arm_l, upper_arm_r, forearm_l, forearm_r,
               thigh_l, thigh_r, calf_l, calf_r]
garments:
  - name: lower
    type: skirt
    prior:
      likely: [hips, thigh_l, thigh_r]
      agnostic: [torso, calf_l, calf_r]
    rings:
      waist: [torso, hips]
      hem: [thigh_l, thigh_r, calf_l, calf_r]
  - name: upper
    type: longsleeve
    prior:
      likely: [torso, hips, upper_arm_l, upper_arm_r, forearm_l, forearm_r]
      agnostic: [neck, hand_l, hand_r, thigh_l, thigh_r]
    rings:
      neck: [neck, head, torso]
      waist: [hips, thigh_l, thigh_r]
      sleeve_l: [forearm_l, hand_l]
      sleeve_r: [forearm_r, hand_r]
