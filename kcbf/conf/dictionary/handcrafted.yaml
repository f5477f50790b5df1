# The system's own hand-crafted lift (system.handcrafted_dictionary; the Dubins car: the paper's 21 functions)
_target_: kcbf.dictionaries.factories.handcrafted
