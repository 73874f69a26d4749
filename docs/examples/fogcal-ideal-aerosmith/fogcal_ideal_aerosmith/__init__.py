"""A fogcal rate-table driver for the Ideal Aerosmith ASCII dialect, with its simulator (README.md).

Derived from public information only (fogcal's hardware reference, §2.1: public code that drove such
tables), not from Ideal Aerosmith's manual: verify every command and reply against the manual of the
controller in the lab before trusting it.
"""
