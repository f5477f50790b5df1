# @package _global_
# A damped linear oscillator under zero feedback: its finite lift is [1, x] (train only, no filter scenario).
defaults:
  - override /system: linear
  - override /backup: linear_feedback
  - override /data: linear_box
  - override /dictionary: eigenfunction
bound:
  symmetry: none     # what auto gives for a system without translation coordinates; said here
