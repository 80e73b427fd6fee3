# The factored filter (model §3, paper Eq. 1 corrected): one Bayes filter per attribute, with the
# per-attribute transitions of the domain's model (given, or derived by the rule of model §3).
name: factored
_target_: dbelief.core.factored.FactoredFilter.from_model
