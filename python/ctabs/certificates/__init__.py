"""Storage certificates (Thm_3a, Con_1–Con_3), their composition (Thm: Comp1) and the closeness
bounds (Thm: closeness1, the exact-law bound), in sound and paper mode.
"""
