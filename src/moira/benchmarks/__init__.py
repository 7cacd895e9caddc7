"""Task catalogues, routing evaluation, closed-loop and offline benchmarks, statistics, reports."""
