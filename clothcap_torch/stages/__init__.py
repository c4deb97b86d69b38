"""The stages of ClothCap, each reading like its section of the paper.

=====================  ========================  ==========================================
paper                  command                   module
=====================  ========================  ==========================================
5.1 single mesh        ``clothcap align``        :mod:`.align` (aligner, robust pose, driver)
5.2 segmentation       ``clothcap segment``      :mod:`.segment` (segmenter, driver)
5.3 multi-cloth        ``clothcap track-garments``  :mod:`.garments` (template, hems, aligner,
                                                 driver)
5.4 undressing         ``clothcap undress``      :mod:`.undress`, :mod:`.captured`
5.4 retargeting        ``clothcap retarget``     :mod:`.dress`
=====================  ========================  ==========================================

:mod:`.runner` is the run machinery they share (manifests, the frame loop, resume); which
file each stage writes where is declared in :mod:`clothcap_torch.io.layout`.
"""
