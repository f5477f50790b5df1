# The paper's hand-crafted dictionary for the configured system (Dubins: 21 functions)
name: handcrafted
