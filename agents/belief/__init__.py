"""Post-hoc and learned Gaussian beliefs for point-estimate recurrent agents (source Ch. 2)."""
