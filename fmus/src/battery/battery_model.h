/* The battery of twin.components.battery in C: its equations, its variables and its state,
 * shared by the FMI 2.0 (fmi2.c) and FMI 3.0 (fmi3.c) co-simulation interfaces, which only
 * translate calls. See README.md for the equations and the interface. */
#ifndef BATTERY_MODEL_H
#define BATTERY_MODEL_H

#include <stddef.h>

/* Where the instance is in FMI's life cycle: what may be set, and what doStep needs. */
typedef enum {
    BATTERY_INSTANTIATED,
    BATTERY_INITIALIZATION,
    BATTERY_STEPPING,
    BATTERY_TERMINATED
} battery_phase;

/* What a variable is to the importer; the table of variables gives each value reference
 * one of these. */
typedef enum {
    BATTERY_INDEPENDENT,
    BATTERY_PARAMETER,
    BATTERY_INPUT,
    BATTERY_OUTPUT
} battery_causality;

/* The value references (BATTERY_E_MAX_MWH, ...), BATTERY_N_VARS and BATTERY_TOKEN: written
 * by the build (twin/fmu/cbuild.py) from the one table both model descriptions come from. */
#include "battery_variables.h"

/* Everything a step changes or reads: an FMU state is a copy of this, and its serialized
 * form is these bytes behind a header. Plain values only, so that copying is saving. */
typedef struct {
    double v[BATTERY_N_VARS];     /* every variable by value reference */
    double e_min_mwh, e_hi_mwh;   /* soc_min and soc_max as energies */
    double p_charge_max_mw;       /* the charge limit held to the inverter rating */
    double p_discharge_max_mw;    /* the discharge limit held to the inverter rating */
    int phase;                    /* a battery_phase */
} battery_state;

/* Where messages go: the FMI file passes its logger through this. */
typedef struct {
    void (*error)(void *env, const char *message);
    void *env;
} battery_log;

void battery_instantiate(battery_state *s);
int battery_enter_initialization(battery_state *s, double start_time_s);
int battery_exit_initialization(battery_state *s, const battery_log *log);
int battery_do_step(battery_state *s, double t_s, double h_s, const battery_log *log);
int battery_get(battery_state *s, const unsigned vr[], size_t n, double value[],
                const battery_log *log);
int battery_set(battery_state *s, const unsigned vr[], size_t n, const double value[],
                const battery_log *log);

/* An FMU state as bytes, and back (refusing bytes that are not one). */
size_t battery_serialized_size(void);
void battery_serialize(const battery_state *s, unsigned char *bytes);
int battery_deserialize(battery_state *s, const unsigned char *bytes, size_t size,
                        const battery_log *log);

#endif
