"""Particle and wall materials."""

from __future__ import annotations

from dataclasses import dataclass

from .errors import check_range

#: the values each property may take (bounds of :func:`warpdem.errors.check_range`) and its unit: one
#: home for :class:`Material`'s checks and for the scene parameters that set a material
#: (``warpdem.scene.param(..., **MATERIAL_BOUNDS["poisson"])``)
MATERIAL_BOUNDS = {
    "young": {"gt": 0.0},
    "poisson": {"gt": -1.0, "lt": 0.5},
    "density": {"gt": 0.0},
    "friction": {"ge": 0.0},
    "damping_ratio": {"ge": 0.0},
}
MATERIAL_UNITS = {"young": "Pa", "density": "kg/m^3"}


@dataclass(frozen=True)
class Material:
    """Elastic and frictional properties of a particle or wall material (SI units).

    young          Young's modulus E [Pa], > 0
    poisson        Poisson's ratio nu [-], in (-1, 0.5)
    density        density rho [kg/m^3], > 0 (unused for walls)
    friction       Coulomb friction coefficient mu [-], >= 0; a pair uses min(mu_i, mu_j)
    damping_ratio  damping ratio h [-], >= 0, dashpot c = 2 h sqrt(m* k); a pair uses the mean
    """

    young: float
    poisson: float
    density: float
    friction: float = 0.0
    damping_ratio: float = 0.0

    def __post_init__(self) -> None:
        for name, bounds in MATERIAL_BOUNDS.items():
            check_range(f"Material.{name}", float(getattr(self, name)), MATERIAL_UNITS.get(name, ""), **bounds)

    @property
    def shear_modulus(self) -> float:
        """G = E / (2 (1 + nu)) [Pa]."""
        return self.young / (2.0 * (1.0 + self.poisson))


def contact_pair(a: Material, b: Material) -> tuple[float, float, float, float]:
    """Mixing rules of one contact between materials ``a`` and ``b``: (E* [Pa], G* [Pa], mu, h).

    1/E* = (1 - nu_a^2)/E_a + (1 - nu_b^2)/E_b                (Hertz modulus; Johnson 1985, eq. 4.22)
    1/G* = 2(2 - nu_a)(1 + nu_a)/E_a + 2(2 - nu_b)(1 + nu_b)/E_b  (Mindlin; Di Renzo & Di Maio 2004, Table 1)
    mu = min(mu_a, mu_b) (a frictionless wall stays frictionless), h = (h_a + h_b) / 2.
    Symmetric in a and b, so both sides of a contact see the same numbers.
    """
    e_star = 1.0 / ((1.0 - a.poisson**2) / a.young + (1.0 - b.poisson**2) / b.young)
    g_star = 1.0 / (
        2.0 * (2.0 - a.poisson) * (1.0 + a.poisson) / a.young + 2.0 * (2.0 - b.poisson) * (1.0 + b.poisson) / b.young
    )
    return e_star, g_star, min(a.friction, b.friction), 0.5 * (a.damping_ratio + b.damping_ratio)
