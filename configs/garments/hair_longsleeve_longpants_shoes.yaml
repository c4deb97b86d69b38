# Garment configuration hair_longsleeve_longpants_shoes: long hair, a long-sleeved top, long
# trousers and shoes, innermost layer first (the hair falls over the top). Labels: 0 is skin,
# then the garments in this order. The class names are 4D-DRESS's (skin, hair, shoe, upper,
# lower, outer), so that a 4D-DRESS take's label files are compared by name.
# Schema: data_schema/garments.schema.json
#
# prior (paper 5.2, Eq. 13, Fig. 4): per semantic body part (clothcap_torch/body/parts.py),
# how plausible the class is there: likely, agnostic or unlikely. Parts a class does not list
# are unlikely for it. The costs of the three levels are segment.prior_* in configs/default.yaml.
# Skin and hair are both likely on the head: the hair's colour is learnt from what is common
# on the head and rare on the hands (segmentation/appearance.py, layered votes).
# rings: the boundary loops of the garment and the body parts each one crosses; a found loop
# is named after the ring whose parts hold most of it.
name: hair_longsleeve_longpants_shoes
skin:
  prior:
    likely: [head, hand_l, hand_r]
    agnostic: [neck, torso, hips, upper_arm_l, upper_arm_r, forearm_l, forearm_r,
               thigh_l, thigh_r, calf_l, calf_r, foot_l, foot_r]
garments:
  - name: shoe
    type: shoes
    prior:
      likely: [foot_l, foot_r]
      agnostic: [calf_l, calf_r]
    rings:
      ankle_l: [calf_l, foot_l]
      ankle_r: [calf_r, foot_r]
  - name: lower
    type: longpants
    prior:
      likely: [hips, thigh_l, thigh_r, calf_l, calf_r]
      agnostic: [torso, foot_l, foot_r]
    rings:
      waist: [torso, hips]
      ankle_l: [calf_l, foot_l]
      ankle_r: [calf_r, foot_r]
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
  - name: hair
    type: hair
    shared_parts: true   # likely only where another class is: colours learnt where they tie
    prior:
      likely: [head]
      agnostic: [neck, torso]
    rings:
      hairline: [head, neck, torso]
