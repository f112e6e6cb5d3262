/*
 * The segment model behind the generic FMI glue: equations only.
 * The equations themselves are generated from softseg/plant_fmu/symbolic.py
 * into segment_equations.c; the variable table and the parameter checks from
 * variables.py into model_config.c.
 */
#include "model.h"
#include "segment_equations.h"

void model_precompute(double *v) {
    segment_precompute(v);
}

void model_derivatives(double *v) {
    segment_derivatives(v);
}

void model_outputs(double *v) {
    segment_outputs(v);
}
