# The projected (Boyen–Koller) filter (model §3b): the factored belief, predicted and updated on
# the joint that the knowledge K(x, y, l) allows. The method's revision acts on its marginals.
name: projected
sweeps: 1                # step 1: IPF sweeps matching the stored marginals (0: K b_x b_y b_l)
knowledge: map           # K: map (the map's cells and areas) | support (of the pairwise `knowledge:` matrices) | uniform (all ones)
