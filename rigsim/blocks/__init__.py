"""The physical blocks of Fig. 1: each a kernel with its named parameter and state records."""
