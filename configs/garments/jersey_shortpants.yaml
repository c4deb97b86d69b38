# Garment configuration jersey_shortpants: its garments, listed from the innermost layer to the outermost.
# Labels: 0 is skin, then the garments in this order. Schema: data_schema/garments.schema.json
name: jersey_shortpants
garments:
  - name: shortpants
    type: shortpants
  - name: jersey
    type: jersey
