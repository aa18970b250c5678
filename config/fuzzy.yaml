# The fuzzy system of the paper's fuzzy sliding-mode controller: sets of its
# Fig. 2, rules of its Table 2 (docs/fuzzy.md). Inputs s and sdot and the output
# T_f are all normalised to [-1, 1] (dimensionless) and share these sets.
# Loaded by fivebar_rt.control.fuzzy.FuzzySystem.from_yaml.

# label: peak (normalised, strictly increasing, first -1, last 1). Each set is
# a triangle rising from the previous set's peak and falling to zero at the
# next set's peak, so the first and last are half-triangles at the ends of
# [-1, 1]. The peaks below are -1, -2/3, -1/3, 0, 1/3, 2/3, 1.
sets:
  NB: -1.0
  NM: -0.6666666666666666
  NS: -0.3333333333333333
  ZE: 0.0
  PS: 0.3333333333333333
  PM: 0.6666666666666666
  PB: 1.0

# Output set of each rule. Rows: the set of sdot; columns: the set of s, in the
# order of `sets` above.
rules:
  #    s: NB  NM  NS  ZE  PS  PM  PB
  NB:   [PB, PB, PB, ZE, ZE, ZE, ZE]
  NM:   [PB, PB, PB, ZE, ZE, ZE, NS]
  NS:   [PB, PB, PM, ZE, ZE, NS, NM]
  ZE:   [PB, PM, PS, ZE, NS, NM, NB]
  PS:   [PM, PS, ZE, ZE, NM, NB, NB]
  PM:   [PS, ZE, ZE, ZE, NB, NB, NB]
  PB:   [ZE, ZE, ZE, ZE, NB, NB, NB]

# The Mamdani operators of the paper; the engine implements exactly these.
conjunction: min            # AND of "sdot is X" and "s is Y"
implication: min            # a rule clips its output set at its firing strength
aggregation: max            # clipped output sets combine by pointwise maximum
defuzzification: centroid   # centre of area over [-1, 1]
