"""LP/MILP/DP/NLP back ends behind one problem-as-arrays interface.

Nothing lives here yet: the criteria of the first release (one strength for the road, a
free strength per pose) are solved in closed form in ``sensopt.criterion``. The HiGHS,
Clarabel (via cvxpy) and dynamic-programming back ends arrive with constrained profiles.
"""
