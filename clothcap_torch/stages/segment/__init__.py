"""Garment segmentation (paper section 5.2, Eq. 11-14): ``clothcap segment``.

Modules: :mod:`.segmenter` (the MRF of one frame, with evidence beyond colour) and
:mod:`.driver` (the sequence, resumable, and what later stages read of its output).
"""
