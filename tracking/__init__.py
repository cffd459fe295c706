"""The control library: the paper's law (BLF), comparison laws A and B, the finite-time observer, funnels,
references, the controller base and the one log schema. Pure math: no I/O, no transports."""
