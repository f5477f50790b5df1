# Multi-agent swap (paper V.B): N robots on a circle drive through the centre to the antipodal point and back,
# each supervised by its own robust Koopman CBF filter (filter=swarm, kcbf/safety/multi_agent.py)
_target_: kcbf.pipeline.scenarios.SwarmSwap
name: swarm
for_system: dubins
n_agents: 5
radius: 0.8             # m, circle of the starts, robots at angle0 + 2 pi i / N heading to the centre
center: [0.0, 0.0]
angle0: 0.0             # rad
goal_offset: auto       # auto: antipodal point for odd N, rotated by pi/N for even N (else each goal is a start)
start_noise:            # perturbation of the starts for eval.py (montecarlo.py draws mc.start_noise instead)
  position: 0.0         # m, uniform in a disc
  heading: 0.0          # rad, uniform in +-heading
obstacles: []           # [[cx, cy, r], ...]
d_min: 0.16             # m, robot-robot barrier ||p_i - p_j||^2 - d_min^2 (0.08 m per robot)
duration: 90.0          # s, upper limit: the episode ends when every robot is back, or at a deadlock
deadlock_time: 10.0     # s in which no unfinished robot got progress_tol closer to its target = deadlock
progress_tol: 0.02      # m
legacy:                 # per robot (kcbf/legacy/dubins.py)
  _target_: kcbf.legacy.GoToGoalAndReturn
  detour_after: 2.0     # s blocked (no progress and speed < blocked_speed) before a keep-right detour; null: greedy
  detour_time: 2.0      # s
  detour_angle: 2.0     # rad to the right of the target bearing
  blocked_speed: 0.02   # m/s
animation: true         # eval.py also writes swap.gif (the predicted backup trajectories drawn)
