# Garment configuration outer_longsleeve_longpants: a jacket or coat open at the front over a
# long-sleeved top and long trousers, innermost layer first. Labels: 0 is skin, then the
# garments in this order. The class names are 4D-DRESS's (skin, hair, shoe, upper, lower,
# outer), so that a 4D-DRESS take's label files are compared by name.
# Schema: data_schema/garments.schema.json
#
# prior (paper 5.2, Eq. 13, Fig. 4): per semantic body part (clothcap_torch/body/parts.py),
# how plausible the class is there: likely, agnostic or unlikely. Parts a class does not list
# are unlikely for it. The costs of the three levels are segment.prior_* in configs/default.yaml.
# rings: the boundary loops of the garment and the body parts each one crosses; a found loop
# is named after the ring whose parts hold most of it. The upper garment shows only down the
# open front: its own hems are hidden under the jacket, and its hidden part is carried by the
# body, as a shirt's hidden waist is.
name: outer_longsleeve_longpants
skin:
  prior:
    likely: [head, hand_l, hand_r, foot_l, foot_r]
    agnostic: [neck, torso, hips, upper_arm_l, upper_arm_r, forearm_l, forearm_r,
               thigh_l, thigh_r, calf_l, calf_r]
garments:
  - name: lower
    type: longpants
    prior:            # the jacket covers the waist: not on the torso
      likely: [hips, thigh_l, thigh_r, calf_l, calf_r]
      agnostic: [foot_l, foot_r]
    rings:
      waist: [torso, hips]
      ankle_l: [calf_l, foot_l]
      ankle_r: [calf_r, foot_r]
  - name: upper
    type: longsleeve
    shared_parts: true   # likely only where another class is: colours learnt where they tie
    prior:
      likely: [torso]
      agnostic: [neck, hips, upper_arm_l, upper_arm_r, forearm_l, forearm_r, hand_l, hand_r]
    rings:
      neck: [neck, head, torso]
      waist: [hips, thigh_l, thigh_r]
      sleeve_l: [forearm_l, hand_l]
      sleeve_r: [forearm_r, hand_r]
  - name: outer
    type: outer
    prior:
      likely: [torso, hips, upper_arm_l, upper_arm_r, forearm_l, forearm_r]
      agnostic: [neck, hand_l, hand_r, thigh_l, thigh_r]
    rings:
      opening: [neck, torso, hips, thigh_l, thigh_r]
      sleeve_l: [forearm_l, hand_l]
      sleeve_r: [forearm_r, hand_r]
