"""
Cones and sets
==============

Every block constrains its residual to a closed convex cone or set:
``Zero`` (equalities), ``Nonpositive``, ``Nonnegative``, ``SecondOrder``
(:math:`\\lVert x\\rVert \\le t` on the last dim, ``t`` first) and
``Box(lower, upper)``. Each provides the projection :math:`P_{\\mathcal K}`, the
per-row violation :math:`\\operatorname{dist}(C_r, \\mathcal K)`, and (cones) the
polar projection.
"""

import matplotlib.pyplot as plt
import torch

from lexalm import cones

# %%
# Moreau's decomposition for the second-order cone in 2-D (t, x): every point
# splits into its projections onto the cone and onto its polar, which are
# orthogonal.
soc = cones.SecondOrder()
z = torch.randn(400, 2, generator=torch.Generator().manual_seed(0)) * 2
p, q = soc.project(z), soc.project_polar(z)
print("max |z - (P_K z + P_K° z)| =", float((z - p - q).abs().max()))
print("max |<P_K z, P_K° z>|      =", float((p * q).sum(1).abs().max()))
fig, ax = plt.subplots(figsize=(5, 5))
for k in range(0, 400, 8):
    ax.plot([z[k, 1], p[k, 1]], [z[k, 0], p[k, 0]], "C0-", lw=0.5)
ax.fill_between([-4, 0, 4], [4, 0, 4], 4, color="C2", alpha=0.2, label="K: |x| <= t")
ax.fill_between([-4, 0, 4], [-4, 0, -4], -4, color="C3", alpha=0.2, label="polar: -K")
ax.set_xlabel("x")
ax.set_ylabel("t")
ax.set_xlim(-4, 4)
ax.set_ylim(-4, 4)
ax.legend()
ax.set_title("points and their projections onto K")
fig.tight_layout()

# %%
# Per-row violations. A row may hold several entries (here two): its violation
# is the 2-norm of its displacement.
c = torch.tensor([[0.5, -1.0], [2.0, 3.0]])
for cone in (cones.Zero(), cones.Nonpositive(), cones.Nonnegative(), cones.Box(-1.0, 1.0)):
    print(f"{cone!r:28} violation per row {cone.violation(c).tolist()}")


# %%
# Writing your own set: implement ``project`` (and ``project_polar`` for a
# cone), set ``event_ndim`` if it acts on trailing dims, and check it the way
# lexalm's own tests do — idempotence and nearest point. Here the Euclidean
# ball of radius ``r`` on the last dim (a set, not a cone).
class Ball(cones.ConvexSet):
    event_ndim = 1

    def __init__(self, radius: float) -> None:
        self.radius = radius

    def project(self, z):
        n = z.norm(dim=-1, keepdim=True)
        return z * (self.radius / n.clamp(min=self.radius))


ball = Ball(1.0)
pts = torch.randn(1000, 3, generator=torch.Generator().manual_seed(1)) * 2
proj = ball.project(pts)
assert torch.allclose(ball.project(proj), proj)  # idempotent
candidates = ball.project(torch.randn(5000, 3, generator=torch.Generator().manual_seed(2)) * 3)
nearest = torch.cdist(pts, candidates).min(1).values
assert ((pts - proj).norm(dim=1) <= nearest + 1e-6).all()  # no point of the set is closer
print("Ball passes the projection checks; violation of (3, 0, 0):", ball.violation(torch.tensor([[3.0, 0, 0]])).item())


# %%
# A cone with its polar: the half-space :math:`\mathcal K = \{x : \mathbf 1^\top x \ge 0\}`
# ("the entries of a row sum to a nonnegative number"). Its polar is the ray
# :math:`\{-t\mathbf 1 : t \ge 0\}`, and
# :math:`P_{\mathcal K^\circ}(z) = \min(\mathbf 1^\top z, 0)\,\mathbf 1/n`. Test it as
# lexalm tests its own cones: Moreau's decomposition with orthogonal parts, the
# polar part in the polar, idempotence.
class NonnegativeSum(cones.Cone):
    event_ndim = 1

    def project_polar(self, z):
        n = z.shape[-1]
        return z.sum(-1, keepdim=True).clamp(max=0) / n * torch.ones_like(z)

    def project(self, z):
        return z - self.project_polar(z)


k = NonnegativeSum()
z = torch.randn(500, 4, generator=torch.Generator().manual_seed(3))
p, q = k.project(z), k.project_polar(z)
assert torch.allclose(p + q, z) and (p * q).sum(-1).abs().max() < 1e-5  # Moreau, orthogonal
assert (p.sum(-1) >= -1e-6).all() and (q <= 1e-7).all() and torch.allclose(q, q.mean(-1, keepdim=True))
assert torch.allclose(k.project(p), p, atol=1e-6)  # idempotent
print("NonnegativeSum passes; violation of rows (1, -3, 0, 0) and (1, 1, 0, 0):",
      k.violation(torch.tensor([[1.0, -3, 0, 0], [1.0, 1, 0, 0]])).tolist())  # fmt: skip
