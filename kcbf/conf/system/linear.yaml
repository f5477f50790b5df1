# x_dot = F x + G u (kcbf/systems/linear.py): a damped oscillator by default. A test system (no filter scenario).
_target_: kcbf.systems.LinearSystem
F: [[0.0, 1.0], [-1.0, -0.5]]
G: [[0.0], [1.0]]
u_max: 100.0
max_speed: 5.0
