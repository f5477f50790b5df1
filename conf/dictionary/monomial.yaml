# Generic: [1, x, monomials up to `degree`, cos/sin of angle coordinates times monomials]
name: monomial
degree: 3
angle_coords: [3]
poly_coords: [2]      # Dubins: monomials of v only (X, Y enter linearly)
trig_degree: 5
