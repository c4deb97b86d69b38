# Garment configuration tshirt_shorts: its garments, listed from the innermost layer to the outermost.
# Labels: 0 is skin, then the garments in this order. Schema: data_schema/garments.schema.json
name: tshirt_shorts
garments:
  - name: shorts
    type: shorts
  - name: tshirt
    type: tshirt
