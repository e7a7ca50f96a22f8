"""Plain-numpy float64 twins of every kernel: the specification the fast kernels are tested against."""
