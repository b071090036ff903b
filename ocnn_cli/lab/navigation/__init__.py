"""Local navigation to a target exemplar (paper Sec. III-C): the policy, its distance field
over an embedder, and the picture of an episode. The bench's navigation metric uses them."""
