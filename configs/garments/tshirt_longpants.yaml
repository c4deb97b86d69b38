# Garment configuration tshirt_longpants: the garments a subject wears, innermost layer first.
# Labels: 0 is skin, then the garments in this order. Schema: data_schema/garments.schema.json
#
# prior (paper 5.2, Eq. 13, Fig. 4): per semantic body part (clothcap_torch/body/parts.py),
# how plausible the class is there: likely, agnostic or unlikely. Parts a class does not list
# are unlikely for it. The costs of the three levels are segment.prior_* in configs/default.yaml.
# rings: the boundary loops of the garment and the body parts each one crosses; a found loop
# is named after the ring whose parts hold most of it.
name: tshirt_longpants
skin:
  prior:
    likely: [head, hand_l, hand_r, foot_l, foot_r]
    agnostic: [neck, torso, hips, upper_arm_l, upper_arm_r, forearm_l, forearm_r,
               thigh_l, thigh_r, calf_l, calf_r]
garments:
  - name: longpants
    type: longpants
    prior:
      likely: [hips, thigh_l, thigh_r, calf_l, calf_r]
      agnostic: [torso, foot_l, foot_r]
    rings:
      waist: [torso, hips]
      ankle_l: [calf_l, foot_l]
      ankle_r: [calf_r, foot_r]
  - name: tshirt
    type: tshirt
    prior:
      likely: [torso, hips, upper_arm_l, upper_arm_r]
      agnostic: [neck, forearm_l, forearm_r, thigh_l, thigh_r]
    rings:
      neck: [neck, head, torso]
      waist: [hips, thigh_l, thigh_r]
      sleeve_l: [upper_arm_l, forearm_l]
      sleeve_r: [upper_arm_r, forearm_r]
