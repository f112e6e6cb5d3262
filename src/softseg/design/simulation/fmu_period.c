/* The FMU period helper: one controller period's FMU calls in one ctypes call (softseg's FmuPeriod).
 *
 * The calls are those of FmuPeriod.python_period in softseg/design/simulation/fmu_instance.py, in its order.
 * The times are computed as Python computes them (t + T - frac is (t + T) - frac); -ffp-contract=off keeps
 * every operation a separately rounded IEEE double one.  The return value is 0, or (status << 4) | stage.
 * Built by softseg.native into its cache folder on first use (docs/performance.md).
 */
#include <stddef.h>
typedef int (*set_fn)(void *, const unsigned int *, size_t, const double *);
typedef int (*get_fn)(void *, const unsigned int *, size_t, double *);
typedef int (*step_fn)(void *, double, double, int);
typedef struct {
    void *c; set_fn set; get_fn get; step_fn step;
    const unsigned int *vr_w; const double *w; size_t n_w;
    const unsigned int *vr_m; double *m; size_t n_m;
    const unsigned int *vr_r; double *r; size_t n_r;
    double T, frac;
} period_t;

int softseg_period(const period_t *p, double t) {
    int s;
    if ((s = p->set(p->c, p->vr_w, p->n_w, p->w))) return (s << 4) | 1;
    if (p->frac > 0.0) {
        if ((s = p->step(p->c, t, p->T - p->frac, 1))) return (s << 4) | 2;
        if ((s = p->get(p->c, p->vr_m, p->n_m, p->m))) return (s << 4) | 3;
        if ((s = p->step(p->c, t + p->T - p->frac, p->frac, 1))) return (s << 4) | 4;
    } else if ((s = p->step(p->c, t, p->T, 1))) {
        return (s << 4) | 2;
    }
    if ((s = p->get(p->c, p->vr_r, p->n_r, p->r))) return (s << 4) | 5;
    return 0;
}
