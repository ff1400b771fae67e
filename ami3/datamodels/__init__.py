"""Data layer: calints reader, OIFITS v2 I/O, observables containers, atomic writes."""
