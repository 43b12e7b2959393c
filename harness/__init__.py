"""The application around the metric library: the bench, reports, the regression gate, comparisons.

It drives `eval` (the metric library) and `pointuv` (the method); neither imports from here.
"""
