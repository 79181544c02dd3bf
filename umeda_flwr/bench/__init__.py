"""Benchmarks behind ``umeda bench`` (DESIGN.md section 7, docs/performance.md).

One module per benchmark (:mod:`~umeda_flwr.bench.sglt`, :mod:`~umeda_flwr.bench.spdp`,
:mod:`~umeda_flwr.bench.diffgno`, :mod:`~umeda_flwr.bench.round`), each with a ``run(...)``
that returns a JSON-able dict; :mod:`~umeda_flwr.bench.timing` holds the interleaved timer
and the peak-memory probe they share.
"""
