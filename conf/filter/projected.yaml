# The projected (Boyen–Koller) filter (model §3b): the factored belief, predicted and updated on
# the joint that the knowledge K allows. The method's revision acts on its marginals.
name: projected
_target_: dbelief.core.projected.ProjectedFilter
sweeps: 1                # step 1: IPF sweeps matching the stored marginals (0: K times the product of the marginals)
knowledge: map           # K: map (the domain's own; fetch: its cells and areas) | support (of the pairwise `knowledge:` matrices) | uniform (all ones) | a knowledge.pt
