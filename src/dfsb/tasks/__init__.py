"""Control tasks as settings and cost terms on ``dfsb.control`` (one module per system, never a
class per variant): ``furuta.py``, the Furuta pendulum's swing-up;
``furuta_greybox.py``, its upright model with the wrist's compliance (the loop's balance)."""
