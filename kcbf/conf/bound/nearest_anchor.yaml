# The bound: exact model error against the nearest anchor's recorded future + flow gain x distance (+ jump);
# its kind (certified | pac | estimated, kcbf/bounds/kinds.py) is recorded in the checkpoint and metrics
symmetry: auto        # auto: the system's declared symmetry (Dubins: se2; translation_coords: translation;
                      # none otherwise); or a kind the system offers (system.symmetry_kinds)
n_candidates: 8       # anchors tried per query (the minimum over valid bounds is valid)
ood_margin: 0.05      # m: flag a state as far from data when its flow term at k = K exceeds this
max_anchors: null     # keep at most this many windows as anchors (random, seeded); null = all
prop2: true           # also store the paper's Proposition 2 constants (a diagnostic; keeps every data state)
groups: null          # {name: indices into the bounded components} bounded separately, e.g. {xy: [0, 1], z: [2]}
first_order: null     # true sensitivities at some anchors: first-order flow term (kcbf/bounds/build.py)
gains: auto           # flow gains: certified (by the first proof of bound.certifier that applies) | pac
                      # (scenario approach, kcbf/bounds/pac.py) | estimated (max of 256 sampled sensitivities
                      # x 1.5) | auto: certified where a proof applies, else pac (the reasons logged)
certifier: auto       # the proofs certified gains come from: policy (its own flow_gain, hand-derived) | pwa
                      # (piecewise-affine loops, kcbf/bounds/pwa.py) | interval (the step as written in torch,
                      # interval arithmetic, kcbf/bounds/smooth.py) | auto: policy, then pwa, then interval
interval:             # the interval certifier (bound.certifier=interval, or auto when the others do not apply)
  cells: 4096         # cells of the distance coordinates' box (cells ** (1 / c) per coordinate)
  rho: 0.05           # gains = (1 + rho) x the largest cell's sensitivity; the margin pays for jumps
  max_dims: 2         # applies to symmetries with at most this many distance coordinates
  chunk: 8192         # cells evaluated together
  kinks: hull         # a clamp / max / min kink inside a cell: hull (both derivatives' hull) | split (two
                      # branches, each its own derivative: the saturating linear loop 1.04-1.25x pwa instead
                      # of 1.05-1.96x, 10-100x slower; docs/certificate.md)
pac:                  # bound.gains=pac: P(flow term fails at a state uniform on the box) <= eps, confidence 1-beta
  eps: 1.0e-3
  beta: 1.0e-6
  samples: null       # N; null: the least, ceil(ln beta / ln(1 - eps)) = 13,809
  pilot: 1000         # states whose largest exact sensitivities shape the gains over k (not the guarantee)
  chunk: 2048         # states per batch
region: null          # {coordinate: [lo, hi]} of distance coordinates: the pac box / the certified box
                      # (null: the anchors' bounding box); the bound is +inf outside it
pac_check: null       # the scenario approach on the whole bound as built (kcbf/bounds/pac_check.py): states
                      # uniform on a box, the least scale of its worst-case terms (gains, jump, first-order
                      # remainder) that covers every sample; kept x max(that, 1); the bound is pac inside the
                      # box. Options: box {coordinate: [lo, hi]} (others: the anchors' bounding box), eps
                      # (1e-3), beta (1e-6), samples (null: the least), seed, rel_tol (1e-3), chunk (512)
