"""What is measured from runs: metrics (:mod:`.metrics`, with the signal processing of
:mod:`.spectral`), figures (:mod:`.plots`), and the studies of the paper's claims
(:mod:`.compare`, :mod:`.sweep`)."""
