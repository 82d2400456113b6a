"""The cylinder-lifting angle-of-repose test: the experiment (`experiment`), the heap measurement
(`heap`) and its plot (`plots`)."""
