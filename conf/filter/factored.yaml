# The factored filter (model §3, paper Eq. 1 corrected): one Bayes filter per attribute.
name: factored
