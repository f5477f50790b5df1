# Certified bound: exact model error against the nearest anchor's recorded future + certified flow gain
symmetry: auto        # auto: the system's declared symmetry (Dubins: se2; translation_coords: translation;
                      # none otherwise); or a kind the system offers (system.symmetry_kinds)
n_candidates: 8       # anchors tried per query (the minimum over valid bounds is valid)
ood_margin: 0.05      # m: flag a state as far from data when its flow term at k = K exceeds this
max_anchors: null     # keep at most this many windows as anchors (random, seeded); null = all
prop2: true           # also store the paper's Proposition 2 constants (a diagnostic; keeps every data state)
groups: null          # {name: indices into the bounded components} bounded separately, e.g. {xy: [0, 1], z: [2]}
first_order: null     # true sensitivities at some anchors: first-order flow term (kcbf/bounds/build.py)
