"""The stages of ClothCap, each reading like its section of the paper."""
