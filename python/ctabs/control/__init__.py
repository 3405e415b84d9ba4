"""Controllers on the finite MDPs: value iteration for safety, reach-avoid and automaton
specifications, and their refinement to the concrete subsystems (Eq_5).
"""
