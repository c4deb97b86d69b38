# Garment configuration dress_shoes: shoes and a dress (sleeveless or short sleeves, to about
# the knees), innermost layer first. Labels: 0 is skin, then the garments in this order.
# The class names are 4D-DRESS's (skin, hair, shoe, upper, lower,
# outer): a dress is one piece from neck to hem, here named upper (an assumption: the dataset's
# documentation at hand does not say which class its dresses carry; rename to match a take's
# label files). Schema: data_schema/garments.schema.json
#
# prior (paper 5.2, Eq. 13, Fig. 4): per semantic body part (clothcap_torch/body/parts.py),
# how plausible the class is there: likely, agnostic or unlikely. Parts a class does not list
# are unlikely for it. The costs of the three levels are segment.prior_* in configs/default.yaml.
# rings: the boundary loops of the garment and the body parts each one crosses; a found loop
# is named after the ring whose parts hold most of it. The dress's skirt part is a template of
# its own below the hips (stages/garments/template.py), as a skirt's is.
name: dress_shoes
skin:
  prior:
    likely: [head, hand_l, hand_r, forearm_l, forearm_r]
    agnostic: [neck, torso, hips, upper_arm_l, upper_arm_r, thigh_l, thigh_r, calf_l, calf_r,
               foot_l, foot_r]
garments:
  - name: shoe
    type: shoes
    prior:
      likely: [foot_l, foot_r]
      agnostic: [calf_l, calf_r]
    rings:
      ankle_l: [calf_l, foot_l]
      ankle_r: [calf_r, foot_r]
  - name: upper
    type: dress
    prior:
      likely: [torso, hips, thigh_l, thigh_r]
      agnostic: [neck, upper_arm_l, upper_arm_r, calf_l, calf_r]
    rings:
      neck: [neck, head, torso]
      sleeve_l: [upper_arm_l, torso]
      sleeve_r: [upper_arm_r, torso]
      hem: [thigh_l, thigh_r, calf_l, calf_r]
