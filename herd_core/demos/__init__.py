"""Human demonstrations: readers for the demonstration formats herd learns from."""
