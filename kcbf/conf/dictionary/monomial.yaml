# Generic: [1, x, monomials up to `degree`, cos/sin of angle coordinates times monomials up to trig_degree]
_target_: kcbf.dictionaries.factories.monomial
degree: 3
poly_coords: auto     # auto: coordinates that are neither angles nor the system's translation_coords
angle_coords: auto    # auto: the system's periodic_coords (period 2 pi); a list must be among them
trig_degree: 5
