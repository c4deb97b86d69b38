# Garment configuration tshirt_longpants: its garments, listed from the innermost layer to the outermost.
# Labels: 0 is skin, then the garments in this order. Schema: data_schema/garments.schema.json
name: tshirt_longpants
garments:
  - name: longpants
    type: longpants
  - name: tshirt
    type: tshirt
