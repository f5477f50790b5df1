# Certified bound: exact model error against the nearest anchor's recorded future + certified flow gain
symmetry: se2         # se2 | translation | none: coordinates the flow is equivariant in are not measured
n_candidates: 8       # anchors tried per query (the minimum over valid bounds is valid)
ood_margin: 0.05      # m: flag a state as far from data when its flow term at k = K exceeds this
max_anchors: null      # keep at most this many windows as anchors (random, seeded); null = all
