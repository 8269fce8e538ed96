"""Design tools: the LQ output regulator, the feedback design and its report."""
