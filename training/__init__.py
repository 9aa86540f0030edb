"""Training and evaluation of CANOR category models. Imports canor_core; nothing imports it."""
